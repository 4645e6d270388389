"""The generation job and its command line (`python -m core infer`).

speech + one reference image + a model file -> DIR/frames, DIR/overlay, DIR/regions.json
(docs/ARCHITECTURE.md).  The audio is decoded and its features computed in a thread
while the model and the reference load; the output folder is swapped in only when
complete.
With `--resume` the job works in a folder keyed by its inputs and settings that survives
a kill, and a rerun keeps the frames already written (docs/ARCHITECTURE.md).
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
import threading
import time

import torch

from . import audio as audio_mod
from .errors import AngieCancelled, AngieInputError
from .framerate import parse_fps
from .lifeline import Lifeline
from .motion import audio_frames_needed, output_frames, predict_motion, resample_motion
from .options import MAX_SECONDS, GenerateOptions, add_decoding_args, check_decoding
from .render import FrameRenderer, resolve_precision, stream_frames
from .runtime import release_memory, resolve_device, setup_worker


class _Background:
    """A function run in a daemon thread (a failing job never waits for it at exit)."""

    def __init__(self, fn, *args):
        self._result = self._error = None
        self._thread = threading.Thread(target=self._run, args=(fn, args), name="angie-audio", daemon=True)
        self._thread.start()

    def _run(self, fn, args):
        try:
            self._result = fn(*args)
        except BaseException as e:   # noqa: BLE001 - re-raised by result()
            self._error = e

    def done(self) -> bool:
        return not self._thread.is_alive()

    def result(self):
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._result


def _peek_config(model_path):
    """The model's config from the file header alone (no tensor read), or None when the
    header cannot tell it (load_model then says why)."""
    from .checkpoint import peek
    try:
        return peek(model_path)[0]
    except Exception:   # noqa: BLE001 - load_model reports it properly
        return None


def prepare_audio(audio_path, cfg, opts: GenerateOptions):
    """Decode the speech and compute its features -> (n_out, mfcc, onset_codes)."""
    # long audio is read block by block (audio.open_audio): memory flat in its length
    src = audio_mod.open_audio(audio_path, cfg.audio.sample_rate, max_seconds=opts.max_seconds)
    try:
        duration = src.n / float(cfg.audio.sample_rate)
        n_out = output_frames(duration, opts.fps, opts.frames)
        if n_out < 1:
            raise AngieInputError(f"--frames {opts.frames} must be at least 1")
        if n_out / opts.fps > opts.max_seconds:
            raise AngieInputError(f"{n_out} frames at {opts.fps:g} fps is longer than the limit of "
                                  f"{opts.max_seconds:g} s; split the audio")
        n_native = audio_frames_needed(n_out, opts.fps)
        mfcc, onset_codes = audio_mod.motion_inputs(src, n_native, cfg)
    finally:
        if hasattr(src, "close"):
            src.close()
    del src
    release_memory()
    return n_out, mfcc, onset_codes


def resume_key(audio_path, image_path, model_path, opts: GenerateOptions, device,
               hashes: dict | None = None) -> str:
    """What a resumable job's frames depend on: the bytes of its three input files (their
    sha256, `hashes` from provenance.input_hashes when given) and every setting but the
    batch size (which never changes frames on the CPU), the writer count and the length
    limit."""
    from .provenance import input_hashes
    hashes = hashes or input_hashes(audio_path, image_path, model_path)
    h = hashlib.sha256()
    for name in ("audio", "image", "model"):
        h.update((hashes.get(f"{name}_sha256") or "?").encode())    # ?: the loader says why
        h.update(b"\0")
    settings = {k: v for k, v in dataclasses.asdict(opts).items() if k not in ("batch_size", "writers", "max_seconds")}
    h.update(json.dumps([settings, str(device), torch.__version__], sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def _load_motion(job, n_out_expected=None):
    """The resumed job's motion (mu_all, Lp_all, n_out), or None."""
    import numpy as np
    from .writer import RESUME_STATE
    path = os.path.join(job.path, RESUME_STATE, "motion.npz")
    try:
        with np.load(path) as z:
            return torch.from_numpy(z["mu"]), torch.from_numpy(z["Lp"]), int(z["n_out"])
    except (OSError, KeyError, ValueError):
        return None


def _save_motion(job, mu_all, Lp_all, n_out) -> None:
    import numpy as np
    from .writer import RESUME_STATE
    folder = os.path.join(job.path, RESUME_STATE)
    try:
        os.makedirs(folder, exist_ok=True)
        tmp = os.path.join(folder, f".motion.tmp-{os.getpid()}.npz")
        np.savez(tmp, mu=mu_all.cpu().numpy(), Lp=Lp_all.cpu().numpy(), n_out=n_out)
        os.replace(tmp, os.path.join(folder, "motion.npz"))
    except OSError:
        pass                        # only a resume would read it: recomputed then


def _check(cancel):
    if cancel is not None and cancel.is_set():
        raise AngieCancelled()


def run_job(audio_path, image_path, model_path, out_dir, opts: GenerateOptions,
            progress=None, cancel: threading.Event | None = None, resume: bool = False,
            lifeline=None) -> dict:
    """The whole job: writes out_dir/frames, out_dir/overlay, out_dir/regions.json.

    out_dir is swapped in only when complete; on any failure or cancel the previous
    out_dir is untouched.  `progress(stage, done, total)` is called as work advances.
    The audio is decoded and its features computed in a thread while the model and the
    reference load.  `resume`: work in the job's resume folder and keep the frames a
    killed run of the same job left there.  `lifeline` (core.lifeline) learns the
    output folder, to remove it if the process must exit without unwinding."""
    from .images import load_reference
    from .models.angie import load_model
    from .writer import OutputDir, adopt_frames

    report = progress or (lambda *a: None)
    if opts.fmt not in ("png", "exr"):
        raise AngieInputError(f"format '{opts.fmt}' is not png or exr")
    check_decoding(opts.sampling, opts.temperature, opts.top_k)
    device = resolve_device(opts.device)
    resolve_precision(device, opts.precision)       # an unknown precision fails before any work
    torch.manual_seed(opts.seed)
    t_start = time.monotonic()

    # the output folder first: one that cannot be written (a file in the way, no
    # permission, a foreign folder) fails before the model, the features and the GPT run
    hashes = None
    if resume:      # the key and the record share one read of each input
        from .provenance import input_hashes
        hashes = input_hashes(audio_path, image_path, model_path)
    key = resume_key(audio_path, image_path, model_path, opts, device, hashes) if resume else None
    with OutputDir(out_dir, resume_key=key) as job:
        if lifeline is not None:
            lifeline.job = job
        report("load", 0, 1)
        cached = _load_motion(job) if job.resumed else None
        cfg = _peek_config(model_path)
        audio_job = (_Background(prepare_audio, audio_path, cfg, opts)
                     if cfg is not None and cached is None else None)
        model = load_model(model_path, device=device)
        cfg = model.cfg
        if audio_job is None and cached is None:
            audio_job = _Background(prepare_audio, audio_path, cfg, opts)
        if audio_job is not None and audio_job.done():
            audio_job.result()                      # bad audio is reported before the picture
        source, _framing = load_reference(image_path, cfg.image_size)
        source = source.to(device)
        renderer = FrameRenderer(model, source, opts.precision)
        _check(cancel)

        from .checkpoint import model_region_parts
        from .direct import record_for_job, shape_motion
        if cached is None:
            report("features", 0, 1)
            n_out, mfcc, onset_codes = audio_job.result()
            _check(cancel)
            report("motion", 0, 1)
            motion = predict_motion(model, mfcc, onset_codes, renderer.mu0, renderer.Lp0, opts)
            del mfcc, onset_codes
            mu_all, Lp_all = resample_motion(motion, n_out, opts.fps)
            del motion
            release_memory()
            # gesture controls (untouched at the defaults)
            mu_all, Lp_all = shape_motion(mu_all, Lp_all, renderer.mu0, renderer.Lp0, opts.energy, opts.freeze)
            if resume:
                _save_motion(job, mu_all, Lp_all, n_out)
        else:
            mu_all, Lp_all, n_out = cached
        _check(cancel)
        first = adopt_frames(job.path, n_out, opts.fmt, opts.overlay) if job.resumed else 0
        if first:
            report("resume", first, n_out)

        record = record_for_job(audio_path, image_path, model_path, opts, n_out,   # inputs are valid here
                                hashes=hashes)
        stats = stream_frames(job.path, renderer, mu_all, Lp_all, opts, report, cancel, provenance=record,
                              first=first, region_parts=model_region_parts(model_path))
        with job._swap:                             # a cancel after the last frame still wins
            _check(cancel)
            job.commit()
    S = cfg.image_size
    return {"out": os.path.abspath(out_dir), "frames": n_out, "fps": opts.fps,
            "width": S, "height": S, "seconds": stats["seconds"],
            "total_seconds": time.monotonic() - t_start}


# --- command line ----------------------------------------------------------------------

def _parse_colors(text):
    if not text:
        return None
    try:
        cols = [tuple(float(v) for v in c.split(",")) for c in text.split(";") if c.strip()]
    except ValueError:
        cols = []
    if not cols or any(len(c) != 4 or not all(0 <= v <= 1 for v in c) for c in cols):
        raise AngieInputError(f"--overlay-colors '{text}' must be 'r,g,b,a;r,g,b,a;...' with values in 0..1")
    return cols


def add_writers_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--writers", type=int, default=0,
                   help="threads writing frames (default 0: auto, by device and cores)")


def check_writers(n: int) -> int:
    if n < 0:
        raise AngieInputError(f"--writers {n} must be 0 (auto) or more")
    return n


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m core infer",
                                description="Generate a co-speech gesture video from speech and one image.")
    p.add_argument("--audio", required=True, help="speech file (wav, flac, mp3, ogg; any rate); "
                   "or, instead, --driving VIDEO: a video whose motion drives the picture")
    p.add_argument("--image", required=True, help="reference picture (png, jpg, exr, tif)")
    p.add_argument("--model", required=True, help="model file (.safetensors)")
    p.add_argument("--out", required=True, help="output folder (frames/, overlay/, regions.json)")
    p.add_argument("--fps", default="25", help="output frame rate, e.g. 25, 29.97, 30000/1001")
    p.add_argument("--frames", type=int, default=None, help="exactly this many frames (default: cover the audio)")
    p.add_argument("--format", dest="fmt", choices=("png", "exr"), default="png")
    p.add_argument("--seed", type=int, default=0)
    add_decoding_args(p)
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--batch-size", type=int, default=None,
                   help="frames per network batch (default: by device; another may move a pixel by 1/255)")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16", "fp16"), default="auto",
                   help="auto: bf16 on a GPU and on a CPU with bf16 hardware (AMX-BF16 or AVX512-BF16), else fp32")
    add_writers_argument(p)
    p.add_argument("--threads", type=int, default=None, help="CPU threads (default: every core)")
    p.add_argument("--no-refine", dest="refine", action="store_false", help="skip the motion refinement")
    p.add_argument("--anchor-s", type=float, default=None,
                   help="drift anchor: decoded motion relaxes to the reference pose with this time "
                        "constant in seconds (0: the paper's plain cumulative sum); default: the "
                        "model's own, the only one its refinement accepts (else add --no-refine)")
    p.add_argument("--no-overlay", dest="overlay", action="store_false")
    p.add_argument("--overlay-width", type=float, default=2.0)
    p.add_argument("--overlay-labels", action="store_true")
    p.add_argument("--overlay-colors", default=None, help="'r,g,b,a;...' one per region, values 0..1")
    p.add_argument("--max-seconds", type=float, default=MAX_SECONDS,
                   help=f"refuse longer audio (default {MAX_SECONDS:g} s)")
    p.add_argument("--no-watermark", dest="watermark", action="store_false",
                   help="leave the invisible watermark out of the frames (the provenance metadata stays)")
    p.add_argument("--progress", choices=("text", "json"), default="text")
    p.add_argument("--resume", action="store_true",
                   help="work in a folder next to --out that survives a kill; running the same "
                        "job again with --resume keeps the frames already written")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="stop (as a cancel) when the process that started this one dies "
                        "(the add-on sets it)")
    p.add_argument("--energy", type=float, default=1.0,
                   help="gesture energy: 0 still, 1 as predicted, up to 2")
    p.add_argument("--freeze", default="", help="regions that keep the reference pose, e.g. 3,7")
    return p


def progress_printer(kind: str, as_json: bool, line=None):
    """progress(stage, done, total, elapsed) of a job: JSON events on stdout (--progress
    json) or lines on stderr for a person; a closed pipe is a cancel through `line`.

    progress(stage, done, total, elapsed, loss=..., eta_s=...) (any keyword fields) is a
    step of a named stage (training): `{"event": "progress", "stage": stage, "done",
    "total", "eta_s", **fields}`.  progress.event(name, text, **fields) prints any other
    event: `{"event": name, **fields}` as JSON, else `text` on stderr (a "skipped" or
    "paused" line goes to stderr in both modes: the one line of a file left out or a stop)."""
    last = [0.0]

    def guarded(fn):
        def call(*args, **kw):
            try:
                fn(*args, **kw)
            except (OSError, ValueError):          # a closed pipe: nobody reads the progress
                if line is None:
                    raise
                line.closed_pipe()
                raise AngieCancelled() from None
        return call

    def _progress(stage, done, total, elapsed=None, **fields):
        now = time.monotonic()
        if stage == "resume":
            if as_json:
                print(json.dumps({"event": "stage", "name": "resume", "kept": done, "total": total}),
                      flush=True)
            else:
                print(f"{kind}: resume: {done} of {total} frames kept", file=sys.stderr, flush=True)
            return
        if fields:
            eta = fields.pop("eta_s", None)
            if eta is None and elapsed and done:
                eta = elapsed / done * (total - done)
            if as_json:
                print(json.dumps({"event": "progress", "stage": stage, "done": done, "total": total,
                                  "eta_s": None if eta is None else round(eta, 1), **fields}),
                      flush=True)
            elif now - last[0] > 1.0 or done == total:
                last[0] = now
                more = "".join(f" {k} {v:.5g}" if isinstance(v, float) else f" {k} {v}"
                               for k, v in fields.items())
                print(f"{kind}: {stage} step {done}/{total}{more}, ETA "
                      f"{'?' if eta is None else f'{eta:.0f} s'}", file=sys.stderr, flush=True)
            return
        if as_json:
            if stage == "frames":
                eta = (elapsed / done * (total - done)) if elapsed and done else None
                print(json.dumps({"event": "progress", "done": done, "total": total,
                                  "eta_s": None if eta is None else round(eta, 1)}), flush=True)
            else:
                print(json.dumps({"event": "stage", "name": stage}), flush=True)
        elif stage != "frames" or now - last[0] > 1.0 or done == total:
            last[0] = now
            if stage == "frames":
                fps = done / elapsed if elapsed else 0.0
                eta = (total - done) / fps if fps else 0.0
                print(f"{kind}: frame {done}/{total} ({100 * done // max(total, 1)}%) {fps:.1f} fps, "
                      f"ETA {eta:.0f} s", file=sys.stderr, flush=True)
            else:
                print(f"{kind}: {stage}", file=sys.stderr, flush=True)

    def _event(event, text, /, **fields):
        if as_json:
            print(json.dumps({"event": event, **fields}), flush=True)
        if text is not None and (not as_json or event in ("skipped", "paused")):
            print(text, file=sys.stderr, flush=True)

    progress = guarded(_progress)
    progress.event = guarded(_event)
    return progress


def main(argv: list[str]) -> int:
    if "--driving" in argv:         # a video drives the motion instead of speech (core/direct.py)
        from .direct import infer_driving_main
        return infer_driving_main(argv)
    from .direct import check_energy, parse_freeze
    a = build_parser().parse_args(argv)
    opts = GenerateOptions(fps=parse_fps(a.fps), frames=a.frames, seed=a.seed, sampling=a.sampling,
                           temperature=a.temperature, top_k=a.top_k, device=a.device,
                           batch_size=a.batch_size, refine=a.refine, anchor_s=a.anchor_s, fmt=a.fmt,
                           overlay=a.overlay, writers=check_writers(a.writers),
                           overlay_width=a.overlay_width, overlay_labels=a.overlay_labels,
                           overlay_colors=_parse_colors(a.overlay_colors), max_seconds=a.max_seconds,
                           precision=a.precision, watermark=a.watermark,
                           energy=check_energy(a.energy), freeze=parse_freeze(a.freeze))
    if a.batch_size is not None and a.batch_size < 1:
        raise AngieInputError(f"--batch-size {a.batch_size} must be at least 1")
    as_json = a.progress == "json"
    cancel = threading.Event()
    line = Lifeline(cancel, watch_parent=a.exit_with_parent, as_json=as_json)
    setup_worker(a.threads)
    progress = progress_printer("infer", as_json, line)

    try:
        _check(cancel)
        result = run_job(a.audio, a.image, a.model, a.out, opts, progress, cancel, resume=a.resume,
                         lifeline=line)
    finally:
        line.finished.set()
    try:
        if as_json:
            print(json.dumps({"event": "done", **result}), flush=True)
        print(f"infer: wrote {result['frames']} frames to {result['out']} in {result['seconds']:.1f} s",
              file=sys.stderr, flush=True)
    except (OSError, ValueError):
        line.closed_pipe()                      # the result is in place; nobody to tell
    return 0
