"""Directing the motion: `python -m core motion` (speech or a driving video -> motion
files, no frames) and `python -m core render` (a motion file -> frames, no audio).

A motion file keeps the exact tensors a job renders from (core/motion_file.py) and the
provenance record of the job that made them, so motion + render writes infer's bytes.
Gesture controls (energy, frozen regions) act on the deltas about the reference pose.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import shutil
import sys
import threading
import time

import torch

from .errors import AngieCancelled, AngieInputError
from .framerate import parse_fps
from .motion_file import encode_exact, frame_values
from .infer import progress_printer
from .options import MAX_SECONDS, GenerateOptions, add_decoding_args, check_decoding
from .regions_file import RegionsFile, read_regions


# --- gesture controls ---------------------------------------------------------------
def parse_freeze(text, num_regions: int | None = None) -> tuple:
    """'3,7' -> (3, 7); regions are numbered from 0 as in regions.json and the overlay."""
    if text is None or str(text).strip() == "":
        return ()
    try:
        ks = sorted({int(v) for v in str(text).split(",") if v.strip()})
    except ValueError:
        raise AngieInputError(f"--freeze '{text}' must be region numbers like 3,7") from None
    if ks and (ks[0] < 0 or (num_regions is not None and ks[-1] >= num_regions)):
        raise AngieInputError(f"--freeze '{text}': regions are numbered 0 to "
                              f"{(num_regions or 1) - 1}; pick among those")
    return tuple(ks)


def check_energy(energy: float) -> float:
    e = float(energy)
    if not 0.0 <= e <= 2.0:
        raise AngieInputError(f"--energy {energy:g} must be between 0 (still) and 2 (twice the gestures)")
    return e


@torch.inference_mode()
def shape_motion(mu, Lp, mu0, Lp0, energy: float = 1.0, freeze=()):
    """Scale each frame's change from the reference pose by `energy` and hold the
    `freeze` regions at the reference pose.  Energy 1 and nothing frozen returns the
    motion untouched (bit for bit, as infer renders it)."""
    if float(energy) == 1.0 and not freeze:
        return mu, Lp
    from .regions import L_EPS
    parse_freeze(",".join(map(str, freeze)), mu0.shape[0])
    e = float(energy)
    mu = (mu0[None] + e * (mu - mu0[None])).clamp(-1.0, 1.0)
    Lp = Lp0[None] + e * (Lp - Lp0[None])
    # a doubled shrink could cross zero: keep the factor a valid Cholesky factor
    Lp = torch.stack([Lp[..., 0].clamp_min(L_EPS), Lp[..., 1], Lp[..., 2].clamp_min(L_EPS)], -1)
    for k in freeze:
        mu[:, k] = mu0[k]
        Lp[:, k] = Lp0[k]
    return mu, Lp


def controls(opts) -> dict:
    """The gesture controls that differ from the default (they join the job's settings)."""
    out = {}
    if float(getattr(opts, "energy", 1.0)) != 1.0:
        out["energy"] = float(opts.energy)
    if getattr(opts, "freeze", ()):
        out["freeze"] = list(opts.freeze)
    return out


def record_for_job(audio_path, image_path, model_path, opts, n_frames: int, extra: dict | None = None,
                   hashes: dict | None = None) -> dict:
    """infer's record (provenance.record_for), with the gesture controls and `extra`
    in its settings when there are any (then the job hash differs, as the frames do)."""
    from .provenance import SETTINGS, job_record, record_for
    more = {**controls(opts), **(extra or {})}
    if not more and not hashes:
        return record_for(audio_path, image_path, model_path, opts, n_frames)
    settings = {k: getattr(opts, k, None) for k in SETTINGS}
    settings["frames"] = int(n_frames)
    settings.update(more)
    return job_record(audio_path, image_path, model_path, settings,
                      watermark=bool(getattr(opts, "watermark", True)), hashes=hashes)


# --- motion files -------------------------------------------------------------------
def _exact_rows(mu, Lp) -> list[str]:
    T = mu.shape[0]
    flat = torch.cat([mu.reshape(T, -1), Lp.reshape(T, -1)], 1).float().cpu()
    return [encode_exact(row) for row in flat.tolist()]


def motion_sha256(rows: list[str]) -> str:
    return hashlib.sha256("\n".join(rows).encode("ascii")).hexdigest()


def write_motion(path, mu, Lp, size: int, fps: float, record: dict | None, source: dict | None = None):
    """mu (N, K, 2), Lp (N, K, 3) -> a motion file (regions.json format + exact values),
    written beside its place and renamed over it."""
    from .regions import L_to_cov, regions_to_pixels
    path = os.path.abspath(os.fspath(path))
    if os.path.isdir(path):
        raise AngieInputError(f"motion output '{path}' is a folder; give a file name like motion.json")
    rows = _exact_rows(mu, Lp)
    mu_px, cov_px = regions_to_pixels(mu.float(), L_to_cov(Lp).float(), size, size)
    mu_px, cov_px = mu_px.cpu().numpy(), cov_px.cpu().numpy()
    extra = {"exact": "z: float32 mu (K, 2) then Lp (K, 3), grid coordinates, base64 (core/motion_file.py)",
             "motion_sha256": motion_sha256(rows), "source": source or {}, "provenance": record}
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        f = RegionsFile(tmp, fps, len(rows), size, size, mu.shape[1], extra)
        for t, row in enumerate(rows):
            f.add(mu_px[t], cov_px[t], row)
        f.close()
        os.replace(tmp, path)
    except OSError as e:
        from .errors import os_error_message
        raise AngieInputError(os_error_message(e, "the motion file", os.path.dirname(path))) from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def load_motion(path, num_regions: int):
    """A motion file -> (mu (N, K, 2), Lp (N, K, 3) float32, its data, exact rows)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise AngieInputError(f"motion file '{path}' does not exist; make one with python -m core motion")
    data = read_regions(path)
    vals = frame_values(path, data, num_regions)
    t = torch.tensor(vals, dtype=torch.float32)
    K = num_regions
    mu, Lp = t[:, :2 * K].reshape(-1, K, 2), t[:, 2 * K:].reshape(-1, K, 3)
    return mu, Lp, data, [encode_exact(v) for v in vals]


@torch.inference_mode()
def reference_regions(model, source):
    """The reference's regions exactly as FrameRenderer computes them (plain fp32 modules)."""
    r = model.region_predictor(source)
    return r["mu"][0], r["Lp"][0]


def _peek_regions(model_path):
    from .infer import _peek_config
    cfg = _peek_config(model_path)
    return None if cfg is None else cfg.num_regions


def take_paths(out, takes: int) -> list[str]:
    if takes == 1:
        return [os.fspath(out)]
    stem, ext = os.path.splitext(os.fspath(out))
    return [f"{stem}_{i}{ext or '.json'}" for i in range(1, takes + 1)]


def motion_job(image_path, model_path, out, opts: GenerateOptions, audio_path=None, driving=None,
               takes: int = 1, progress=None) -> dict:
    """Motion files only (no frames): one per take (seeds seed, seed + 1, ...)."""
    from .images import load_reference
    from .infer import prepare_audio
    from .models.angie import load_model
    from .runtime import resolve_device
    report = progress or (lambda *a: None)
    if (audio_path is None) == (driving is None):
        raise AngieInputError("give either --audio (speech) or --driving (a video), not both or neither")
    if not 1 <= int(takes) <= 16:
        raise AngieInputError(f"--takes {takes} must be between 1 and 16")
    check_energy(opts.energy)
    check_decoding(opts.sampling, opts.temperature, opts.top_k)
    if driving is not None:
        from .transfer import probe_driving
        probe_driving(driving)
    t0 = time.monotonic()
    device = resolve_device(opts.device)
    torch.manual_seed(opts.seed)
    report("load", 0, 1)
    model = load_model(model_path, device=device)
    cfg = model.cfg
    parse_freeze(",".join(map(str, opts.freeze)), cfg.num_regions)
    source, _ = load_reference(image_path, cfg.image_size)
    mu0, Lp0 = reference_regions(model, source.to(device))
    paths = take_paths(out, int(takes))
    if driving is not None:
        from .provenance import file_sha256
        from .transfer import motion_from_video
        report("motion", 0, 1)
        mu, Lp = motion_from_video(model, driving, mu0, Lp0, opts.fps, opts.frames, opts.max_seconds)
        mu, Lp = shape_motion(mu, Lp, mu0, Lp0, opts.energy, opts.freeze)
        rec = record_for_job(None, image_path, model_path, opts, mu.shape[0],
                             {"driving_sha256": file_sha256(driving)}, hashes={"audio_sha256": "none"})
        write_motion(paths[0], mu, Lp, cfg.image_size, opts.fps, rec, {"driving": os.path.abspath(driving)})
        n_out = mu.shape[0]
    else:
        from .motion import predict_motion, resample_motion
        report("features", 0, 1)
        n_out, mfcc, onset = prepare_audio(audio_path, cfg, opts)
        for i, p in enumerate(paths):
            o = dataclasses.replace(opts, seed=opts.seed + i)
            if takes > 1 and o.sampling == "top1":
                o.sampling = "sample"        # the most probable codes would be the same take N times
            report("motion", i, len(paths))
            m = predict_motion(model, mfcc, onset, mu0, Lp0, o)
            mu, Lp = resample_motion(m, n_out, o.fps)
            mu, Lp = shape_motion(mu, Lp, mu0, Lp0, o.energy, o.freeze)
            rec = record_for_job(audio_path, image_path, model_path, o, n_out)
            write_motion(p, mu, Lp, cfg.image_size, o.fps, rec,
                         {"audio": os.path.abspath(audio_path), "seed": o.seed, "take": i + 1,
                          "energy": o.energy, "freeze": list(o.freeze)})
    return {"motions": [os.path.abspath(p) for p in paths], "frames": int(n_out),
            "seconds": time.monotonic() - t0}


# --- rendering a motion -------------------------------------------------------------
def render_record(data: dict, rows: list[str], image_path, model_path, opts, n: int) -> dict:
    """The motion file's own record when the motion, the picture, the model and the
    settings that shape the frames are those it was made with (so the frames are
    infer's bytes); else a record of this render that names the job it came from."""
    from .provenance import file_sha256, job_record
    rec = data.get("provenance") if isinstance(data.get("provenance"), dict) else None
    sha = motion_sha256(rows)
    img, mdl = file_sha256(image_path), file_sha256(model_path)
    if rec is not None and data.get("motion_sha256") == sha and rec.get("image_sha256") == img \
            and rec.get("model_sha256") == mdl:
        try:
            s = json.loads(rec.get("settings") or "{}")
        except ValueError:
            s = {}
        if s.get("fmt") == opts.fmt and s.get("precision") == opts.precision and "job_hash" in rec:
            out = dict(rec)
            out["watermark"] = "on" if opts.watermark else "off"
            return out
    settings = {"from_job": rec.get("job_hash") if rec else None, "motion_sha256": sha,
                "fps": opts.fps, "frames": int(n), "fmt": opts.fmt, "precision": opts.precision,
                "seed": int(rec.get("seed", 0)) if rec else 0}
    return job_record(None, image_path, model_path, settings, watermark=bool(opts.watermark),
                      hashes={"audio_sha256": (rec or {}).get("audio_sha256") or "none",
                              "image_sha256": img, "model_sha256": mdl})


def parse_range(text, n: int):
    """'A-B' (frame numbers from 1, as the files) -> (A, B)."""
    if text is None:
        return None
    try:
        a, _, b = str(text).partition("-")
        a, b = int(a), int(b or a)
    except ValueError:
        raise AngieInputError(f"--frames '{text}' must be a range like 40-60") from None
    if not 1 <= a <= b <= n:
        raise AngieInputError(f"--frames '{text}' is outside the motion's frames 1-{n}")
    return a, b


def _kept_frames(keep_from, frames_in: list, opts) -> dict:
    """{frame number: that job's regions.json frame} for the frames whose motion, as the
    motion file gives it, is the one the job in `keep_from` rendered (and whose files are
    there): those are copied, not rendered."""
    if not keep_from:
        return {}
    try:
        old = read_regions(os.path.join(keep_from, "regions.json"))["frames"]
    except AngieInputError:
        return {}
    keep = {}
    for i, fr in enumerate(frames_in):
        if i < len(old) and old[i].get("mu") == fr.get("mu") and old[i].get("cov") == fr.get("cov"):
            names = [os.path.join(keep_from, "frames", f"frame_{i + 1:06d}.{opts.fmt}")]
            if opts.overlay:
                names.append(os.path.join(keep_from, "overlay", f"frame_{i + 1:06d}.{opts.fmt}"))
            if all(os.path.isfile(p) for p in names):
                keep[i + 1] = old[i]
    return keep


def _runs(numbers):
    numbers = sorted(numbers)
    runs = []
    for n in numbers:
        if runs and runs[-1][1] == n - 1:
            runs[-1][1] = n
        else:
            runs.append([n, n])
    return runs


def render_job(motion_path, image_path, model_path, out, opts: GenerateOptions, frames=None,
               keep_from=None, progress=None, cancel: threading.Event | None = None, lifeline=None) -> dict:
    """Frames, overlay and regions.json of a motion file into the atomic folder `out`:
    every frame, or the range `frames`, less the frames `keep_from` already shows."""
    import numpy as np

    from .images import load_reference
    from .models.angie import load_model
    from .provenance import writer_options
    from .regions import L_to_cov, regions_to_pixels
    from .render import FrameRenderer, resolve_precision, stream_frames
    from .runtime import resolve_device
    from .writer import OutputDir
    report = progress or (lambda *a: None)
    if opts.fmt not in ("png", "exr"):
        raise AngieInputError(f"format '{opts.fmt}' is not png or exr")
    K = _peek_regions(model_path)
    if K is not None:
        mu, Lp, data, rows = load_motion(motion_path, K)     # a bad motion fails before any work
    device = resolve_device(opts.device)
    resolve_precision(device, opts.precision)
    t0 = time.monotonic()
    with OutputDir(out) as job:
        if lifeline is not None:
            lifeline.job = job          # a forced exit removes this partial folder
        report("load", 0, 1)
        model = load_model(model_path, device=device)
        if K is None:
            mu, Lp, data, rows = load_motion(motion_path, model.cfg.num_regions)
        opts = dataclasses.replace(opts, fps=float(data["fps"]))
        N = mu.shape[0]
        rng = parse_range(frames, N)
        source, _ = load_reference(image_path, model.cfg.image_size)
        renderer = FrameRenderer(model, source.to(device), opts.precision)
        record = render_record(data, rows, image_path, model_path, opts, N)
        S = model.cfg.image_size
        mu, Lp = mu.to(device), Lp.to(device)
        from .checkpoint import model_region_parts
        parts = model_region_parts(model_path)          # the Regions list names them
        if rng is None and not keep_from:
            stats = stream_frames(job.path, renderer, mu, Lp, opts, report, cancel, provenance=record,
                                  region_parts=parts)
            rendered = N
        else:
            # regions.json of every frame, as stream_frames rounds it
            mu_px, cov_px = regions_to_pixels(mu.float(), L_to_cov(Lp).float(), S, S)
            mu_px, cov_px = mu_px.cpu().numpy(), cov_px.cpu().numpy()
            wanted = set(range(rng[0], rng[1] + 1)) if rng else set(range(1, N + 1))
            old = _kept_frames(keep_from, data["frames"], opts)
            kept = set(old) & wanted
            todo = sorted(wanted - kept)
            for n in kept:      # a kept frame's regions as that job wrote them (float32 values)
                mu_px[n - 1] = np.asarray(old[n]["mu"], np.float32)
                cov_px[n - 1] = np.asarray(old[n]["cov"], np.float32)
            subs = ["frames"] + (["overlay"] if opts.overlay else [])
            for s in subs:
                os.makedirs(os.path.join(job.path, s), exist_ok=True)
            name = f"frame_{{:06d}}.{opts.fmt}"
            for n in sorted(kept):
                for s in subs:
                    shutil.copyfile(os.path.join(keep_from, s, name.format(n)),
                                    os.path.join(job.path, s, name.format(n)))
            done = [len(kept)]

            def sub_report(stage, d, total, elapsed=None):
                if stage == "frames":
                    report("frames", done[0] + d, len(wanted), elapsed)
                else:
                    report(stage, d, total)
            for i, (a, b) in enumerate(_runs(todo)):
                # a run is rendered as a job of its own (frames numbered from 1) and its
                # files renamed: a file's bytes do not depend on its number
                scratch = os.path.join(job.path, f".run-{i}")
                os.makedirs(scratch)
                stream_frames(scratch, renderer, mu[a - 1:b], Lp[a - 1:b], opts, sub_report, cancel,
                              provenance=record)
                for s in subs:
                    for j in range(b - a + 1):
                        os.replace(os.path.join(scratch, s, name.format(j + 1)),
                                   os.path.join(job.path, s, name.format(a + j)))
                shutil.rmtree(scratch)
                done[0] += b - a + 1
            rf = RegionsFile(os.path.join(job.path, "regions.json"), opts.fps, N, S, S, mu.shape[1],
                             {"region_parts": parts} if parts else None)
            for t in range(N):
                rf.add(mu_px[t], cov_px[t])
            rf.close()
            writer_options(record, False, job.path)       # provenance.json
            rendered = len(todo)
            stats = {"seconds": time.monotonic() - t0}
        write_motion(os.path.join(job.path, "motion.json"), mu, Lp, S, opts.fps, record,
                     {"motion": os.path.abspath(os.fspath(motion_path))})
        with job._swap:                             # a cancel after the last frame still wins
            if cancel is not None and cancel.is_set():
                raise AngieCancelled()
            job.commit()
    return {"out": os.path.abspath(os.fspath(out)), "frames": N, "rendered": rendered,
            "fps": opts.fps, "width": S, "height": S, "seconds": stats["seconds"],
            "total_seconds": time.monotonic() - t0}


# --- command lines ----------------------------------------------------------------------
def _lifeline(a, as_json: bool):
    """(cancel event, Lifeline): SIGTERM/SIGINT cancel; with --exit-with-parent so does
    the parent's death (core.lifeline), as for infer."""
    from .lifeline import Lifeline
    cancel = threading.Event()
    return cancel, Lifeline(cancel, watch_parent=a.exit_with_parent, as_json=as_json)


def _common(p, frames_help):
    p.add_argument("--image", required=True, help="reference picture (png, jpg, exr, tif)")
    p.add_argument("--model", required=True, help="model file (.safetensors)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--threads", type=int, default=None, help="CPU threads (default: every core)")
    p.add_argument("--progress", choices=("text", "json"), default="text")
    p.add_argument("--frames", default=None, help=frames_help)
    p.add_argument("--exit-with-parent", action="store_true",
                   help="stop (as a cancel) when the process that started this one dies (the add-on sets it)")


def _controls(p):
    p.add_argument("--energy", type=float, default=1.0,
                   help="gesture energy: 0 still, 1 as predicted, up to 2 (the deltas about the reference pose scaled)")
    p.add_argument("--freeze", default="", help="regions that keep the reference pose, e.g. 3,7")


def motion_parser():
    p = argparse.ArgumentParser(prog="python -m core motion",
                                description="Speech (or a driving video) to motion files, no frames.")
    p.add_argument("--audio", default=None, help="speech file")
    p.add_argument("--driving", default=None, help="a video whose motion is carried onto the picture")
    p.add_argument("--out", required=True, help="motion file (regions.json format); takes: OUT_1.json ...")
    _common(p, "exactly this many frames (default: cover the audio or the video)")
    p.add_argument("--fps", default="25")
    p.add_argument("--seed", type=int, default=0)
    add_decoding_args(p)
    p.add_argument("--no-refine", dest="refine", action="store_false")
    p.add_argument("--anchor-s", type=float, default=None)
    p.add_argument("--format", dest="fmt", choices=("png", "exr"), default="png",
                   help="the frame format the motion's record names (render reuses the record for it)")
    p.add_argument("--max-seconds", type=float, default=MAX_SECONDS)
    p.add_argument("--takes", type=int, default=1, help="N seeded takes (seed, seed+1, ...; sampled codes)")
    _controls(p)
    return p


#: what only speech-driven motion reads: (argparse dest, the flag as the refusal names it)
SPEECH_ONLY = (("audio", "--audio"), ("resume", "--resume"), ("refine", "--no-refine"),
               ("anchor_s", "--anchor-s"), ("sampling", "--sampling sample"),
               ("temperature", "--temperature"), ("top_k", "--top-k"), ("takes", "--takes"))


def refuse_speech_only(a: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    """With --driving, the flags that only speech-driven motion reads (given other than
    the parser's default) are refused in one line instead of being ignored."""
    given = [flag for dest, flag in SPEECH_ONLY
             if hasattr(a, dest) and getattr(a, dest) != parser.get_default(dest)]
    if given:
        raise AngieInputError(f"{', '.join(given)} cannot be used with --driving (the motion is read from the "
                              f"video, not predicted from speech); leave {'it' if len(given) == 1 else 'them'} out")


def motion_main(argv) -> int:
    from .runtime import setup_worker
    p = motion_parser()
    a = p.parse_args(argv)
    if a.driving is not None:
        refuse_speech_only(a, p)
    frames = None if a.frames is None else int(a.frames)
    opts = GenerateOptions(fps=parse_fps(a.fps), frames=frames, seed=a.seed, sampling=a.sampling,
                           temperature=a.temperature, top_k=a.top_k, device=a.device, refine=a.refine,
                           anchor_s=a.anchor_s, fmt=a.fmt, max_seconds=a.max_seconds,
                           energy=check_energy(a.energy), freeze=parse_freeze(a.freeze))
    setup_worker(a.threads)
    as_json = a.progress == "json"
    res = motion_job(a.image, a.model, a.out, opts, audio_path=a.audio, driving=a.driving,
                     takes=a.takes, progress=progress_printer("motion", as_json))
    if as_json:
        print(json.dumps({"event": "done", "out": res["motions"][0], **res}), flush=True)
    print(f"motion: wrote {len(res['motions'])} motion file(s) of {res['frames']} frames in "
          f"{res['seconds']:.1f} s: {', '.join(res['motions'])}", file=sys.stderr)
    return 0


def render_parser():
    p = argparse.ArgumentParser(prog="python -m core render",
                                description="Frames and overlay from a motion file, no audio.")
    p.add_argument("--motion", required=True, help="motion file (python -m core motion, or an edited one)")
    p.add_argument("--out", required=True, help="output folder (frames/, overlay/, regions.json)")
    _common(p, "only frames A-B (numbered from 1, as the files)")
    p.add_argument("--format", dest="fmt", choices=("png", "exr"), default=None,
                   help="default: the format the motion's job named, else png")
    p.add_argument("--keep-from", default=None,
                   help="a job folder whose frames with the same motion are copied instead of rendered")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--no-overlay", dest="overlay", action="store_false")
    p.add_argument("--overlay-width", type=float, default=2.0)
    p.add_argument("--overlay-labels", action="store_true")
    p.add_argument("--overlay-colors", default=None, help="'r,g,b,a;...' one per region, values 0..1")
    p.add_argument("--no-watermark", dest="watermark", action="store_false")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16", "fp16"), default="auto",
                   help="auto: what the hardware runs best (as infer)")
    from .infer import add_writers_argument
    add_writers_argument(p)
    return p


def _motion_fmt(path) -> str:
    """The frame format named by the record of the job that made the motion."""
    from .regions_file import read_header
    try:
        rec = read_header(path).get("provenance") or {}
        fmt = json.loads(rec.get("settings") or "{}").get("fmt")
    except (AngieInputError, ValueError, AttributeError):
        fmt = None
    return fmt if fmt in ("png", "exr") else "png"


def render_main(argv) -> int:
    from .infer import _parse_colors, check_writers
    from .runtime import setup_worker
    a = render_parser().parse_args(argv)
    if a.batch_size is not None and a.batch_size < 1:
        raise AngieInputError(f"--batch-size {a.batch_size} must be at least 1")
    opts = GenerateOptions(device=a.device, batch_size=a.batch_size, fmt=a.fmt or _motion_fmt(a.motion),
                           overlay=a.overlay, overlay_width=a.overlay_width,
                           overlay_labels=a.overlay_labels, watermark=a.watermark, precision=a.precision,
                           overlay_colors=_parse_colors(a.overlay_colors), writers=check_writers(a.writers))
    as_json = a.progress == "json"
    cancel, line = _lifeline(a, as_json)
    setup_worker(a.threads)
    try:
        res = render_job(a.motion, a.image, a.model, a.out, opts, a.frames, a.keep_from,
                         progress_printer("render", as_json, line), cancel, lifeline=line)
    finally:
        line.finished.set()
    if as_json:
        print(json.dumps({"event": "done", **res}), flush=True)
    print(f"render: wrote {res['frames']} frames ({res['rendered']} rendered) to {res['out']} "
          f"in {res['seconds']:.1f} s", file=sys.stderr)
    return 0


def infer_driving_main(argv) -> int:
    """`python -m core infer --driving VIDEO ...`: the motion of the video, then its frames,
    in one job folder (motion.json beside the frames)."""
    from .runtime import setup_worker
    from .infer import _parse_colors, build_parser, check_writers
    p = build_parser()
    for act in p._actions:            # the speech is not needed when a video drives
        if act.dest == "audio":
            act.required = False
    p.add_argument("--driving", required=True)
    a = p.parse_args(argv)
    refuse_speech_only(a, p)
    opts = GenerateOptions(fps=parse_fps(a.fps), frames=a.frames, seed=a.seed, device=a.device,
                           batch_size=a.batch_size, fmt=a.fmt, overlay=a.overlay,
                           overlay_width=a.overlay_width, overlay_labels=a.overlay_labels,
                           max_seconds=a.max_seconds, precision=a.precision, watermark=a.watermark,
                           energy=check_energy(a.energy), freeze=parse_freeze(a.freeze),
                           overlay_colors=_parse_colors(a.overlay_colors), writers=check_writers(a.writers))
    as_json = a.progress == "json"
    cancel, line = _lifeline(a, as_json)
    setup_worker(a.threads)
    report = progress_printer("infer", as_json, line)
    import tempfile
    try:
        with tempfile.TemporaryDirectory(prefix="angie-drive-") as tmp:
            m = os.path.join(tmp, "motion.json")
            motion_job(a.image, a.model, m, opts, driving=a.driving, progress=report)
            res = render_job(m, a.image, a.model, a.out, opts, progress=report, cancel=cancel,
                             lifeline=line)
    finally:
        line.finished.set()
    if as_json:
        print(json.dumps({"event": "done", **res}), flush=True)
    print(f"infer: wrote {res['frames']} frames to {res['out']} in {res['seconds']:.1f} s", file=sys.stderr)
    return 0
