"""The generation job and its command line (`python -m core infer`).

speech + one reference image + a model file -> DIR/frames, DIR/overlay, DIR/regions.json
(docs/ARCHITECTURE.md).  The audio is decoded and its features computed in a thread
while the model and the reference load; the output folder is swapped in only when
complete.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time

import torch

from . import audio as audio_mod
from .errors import AngieInputError
from .framerate import parse_fps
from .motion import audio_frames_needed, output_frames, predict_motion, resample_motion
from .options import GenerateOptions
from .regions import ANCHOR_S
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
    from .checkpoint import check_metadata, read_header
    try:
        meta, _ = read_header(model_path)
        return check_metadata(os.fspath(model_path), meta)[0]
    except Exception:   # noqa: BLE001 - load_model reports it properly
        return None


def prepare_audio(audio_path, cfg, opts: GenerateOptions):
    """Decode the speech and compute its features -> (n_out, mfcc, onset_codes)."""
    wave = audio_mod.load_audio(audio_path, cfg.audio.sample_rate, max_seconds=opts.max_seconds)
    duration = audio_mod.audio_duration(wave, cfg.audio.sample_rate)
    n_out = output_frames(duration, opts.fps, opts.frames)
    if n_out < 1:
        raise AngieInputError(f"--frames {opts.frames} must be at least 1")
    if n_out / opts.fps > opts.max_seconds:
        raise AngieInputError(f"{n_out} frames at {opts.fps:g} fps is longer than the limit of "
                              f"{opts.max_seconds:g} s; split the audio")
    mfcc, onset_codes = audio_mod.motion_inputs(wave, audio_frames_needed(n_out, opts.fps), cfg)
    del wave
    release_memory()
    return n_out, mfcc, onset_codes


def run_job(audio_path, image_path, model_path, out_dir, opts: GenerateOptions,
            progress=None, cancel: threading.Event | None = None) -> dict:
    """The whole job: writes out_dir/frames, out_dir/overlay, out_dir/regions.json.

    out_dir is swapped in only when complete; on any failure or cancel the previous
    out_dir is untouched.  `progress(stage, done, total)` is called as work advances.
    The audio is decoded and its features computed in a thread while the model and the
    reference load."""
    from .images import load_reference
    from .models.angie import load_model
    from .writer import OutputDir

    report = progress or (lambda *a: None)
    if opts.fmt not in ("png", "exr"):
        raise AngieInputError(f"format '{opts.fmt}' is not png or exr")
    if opts.sampling not in ("top1", "sample"):
        raise AngieInputError(f"sampling '{opts.sampling}' is not top1 or sample")
    device = resolve_device(opts.device)
    resolve_precision(device, opts.precision)       # an unknown precision fails before any work
    torch.manual_seed(opts.seed)
    t_start = time.monotonic()

    # the output folder first: one that cannot be written (a file in the way, no
    # permission, a foreign folder) fails before the model, the features and the GPT run
    with OutputDir(out_dir) as job:
        report("load", 0, 1)
        cfg = _peek_config(model_path)
        audio_job = _Background(prepare_audio, audio_path, cfg, opts) if cfg is not None else None
        model = load_model(model_path, device=device)
        cfg = model.cfg
        if audio_job is None:
            audio_job = _Background(prepare_audio, audio_path, cfg, opts)
        if audio_job.done():
            audio_job.result()                      # bad audio is reported before the picture
        source, _framing = load_reference(image_path, cfg.image_size)
        source = source.to(device)
        renderer = FrameRenderer(model, source, opts.precision)

        report("features", 0, 1)
        n_out, mfcc, onset_codes = audio_job.result()
        report("motion", 0, 1)
        motion = predict_motion(model, mfcc, onset_codes, renderer.mu0, renderer.Lp0, opts)
        del mfcc, onset_codes
        mu_all, Lp_all = resample_motion(motion, n_out, opts.fps)
        del motion
        release_memory()

        stats = stream_frames(job.path, renderer, mu_all, Lp_all, opts, report, cancel)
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m core infer",
                                description="Generate a co-speech gesture video from speech and one image.")
    p.add_argument("--audio", required=True, help="speech file (wav, flac, mp3, ogg; any rate)")
    p.add_argument("--image", required=True, help="reference picture (png, jpg, exr, tif)")
    p.add_argument("--model", required=True, help="model file (.safetensors)")
    p.add_argument("--out", required=True, help="output folder (frames/, overlay/, regions.json)")
    p.add_argument("--fps", default="25", help="output frame rate, e.g. 25, 29.97, 30000/1001")
    p.add_argument("--frames", type=int, default=None, help="exactly this many frames (default: cover the audio)")
    p.add_argument("--format", dest="fmt", choices=("png", "exr"), default="png")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sampling", choices=("top1", "sample"), default="top1",
                   help="top1: most probable code (the paper); sample: seeded sampling")
    p.add_argument("--temperature", type=float, default=1.0)
    p.add_argument("--top-k", type=int, default=None)
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--batch-size", type=int, default=None,
                   help="frames per network batch (default: by device; another may move a pixel by 1/255)")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16", "fp16"), default="auto",
                   help="auto: bf16 on a GPU and on a CPU with bf16 hardware (AMX-BF16 or AVX512-BF16), else fp32")
    p.add_argument("--threads", type=int, default=None, help="CPU threads (default: every core)")
    p.add_argument("--no-refine", dest="refine", action="store_false", help="skip the motion refinement")
    p.add_argument("--anchor-s", type=float, default=ANCHOR_S,
                   help="drift anchor: decoded motion relaxes to the reference pose with this time "
                        "constant in seconds (0: the paper's plain cumulative sum)")
    p.add_argument("--no-overlay", dest="overlay", action="store_false")
    p.add_argument("--overlay-width", type=float, default=2.0)
    p.add_argument("--overlay-labels", action="store_true")
    p.add_argument("--overlay-colors", default=None, help="'r,g,b,a;...' one per region, values 0..1")
    p.add_argument("--max-seconds", type=float, default=20 * 60.0,
                   help="refuse longer audio (default 1200 s)")
    p.add_argument("--progress", choices=("text", "json"), default="text")
    return p


def main(argv: list[str]) -> int:
    a = build_parser().parse_args(argv)
    opts = GenerateOptions(fps=parse_fps(a.fps), frames=a.frames, seed=a.seed, sampling=a.sampling,
                           temperature=a.temperature, top_k=a.top_k, device=a.device,
                           batch_size=a.batch_size, refine=a.refine, anchor_s=a.anchor_s, fmt=a.fmt,
                           overlay=a.overlay,
                           overlay_width=a.overlay_width, overlay_labels=a.overlay_labels,
                           overlay_colors=_parse_colors(a.overlay_colors), max_seconds=a.max_seconds,
                           precision=a.precision)
    if a.batch_size is not None and a.batch_size < 1:
        raise AngieInputError(f"--batch-size {a.batch_size} must be at least 1")
    setup_worker(a.threads)
    cancel = threading.Event()

    def on_signal(signum, frame):
        cancel.set()
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    as_json = a.progress == "json"
    last = [0.0]

    def progress(stage, done, total, elapsed=None):
        now = time.monotonic()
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
                print(f"infer: frame {done}/{total} ({100 * done // total}%) {fps:.1f} fps, "
                      f"ETA {eta:.0f} s", file=sys.stderr, flush=True)
            else:
                print(f"infer: {stage}", file=sys.stderr, flush=True)

    result = run_job(a.audio, a.image, a.model, a.out, opts, progress, cancel)
    if as_json:
        print(json.dumps({"event": "done", **result}), flush=True)
    print(f"infer: wrote {result['frames']} frames to {result['out']} in {result['seconds']:.1f} s",
          file=sys.stderr)
    return 0
