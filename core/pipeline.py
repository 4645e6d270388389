"""Inference: speech + one reference image + a trained model -> frames and regions.

The steps follow the paper (section 3):
1. audio features at the model's native 25 fps: MFCC windows (28 x 12 per frame) and
   onset features pooled to the code rate (one code per 8 frames);
2. the reference image's regions (mu, L) by the motion estimator, once per job;
3. the Co-Speech GPT picks d_mu and d_L codes from the onset features (top-1 as in
   the paper, or seeded sampling); the first code is the VQ's rest code (the code
   of "no motion"), so every video starts from the reference pose;
4. the VQ decoder turns codes into d_mu, d_L; a cumulative sum from the reference
   regions gives the motion pattern; the refinement network adds per-frame residuals
   from the MFCC (the rhythmic part);
5. the motion is resampled from 25 fps to the requested rate (frame n shows time
   n / fps) and every frame is rendered by the flow predictor and generator against
   the reference, whose encoder features are computed once.
Frames stream to disk in batches; memory does not grow with the audio.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
import torch

from . import audio as audio_mod
from .errors import AngieCancelled, AngieInputError

NATIVE_FPS = 25


@dataclass
class GenerateOptions:
    fps: float = 25.0
    frames: int | None = None          # force this many output frames (default: cover the audio)
    seed: int = 0
    sampling: str = "top1"              # "top1" (the paper) or "sample"
    temperature: float = 1.0
    top_k: int | None = None
    device: str = "auto"
    batch_size: int | None = None       # frames per network batch (default by device)
    refine: bool = True                 # add the rhythmic refinement residuals
    fmt: str = "png"                    # "png" (sRGB 8-bit) or "exr" (half, scene-linear)
    overlay: bool = True
    overlay_width: float = 2.0
    overlay_labels: bool = False
    overlay_colors: list | None = None  # K (r, g, b, a) tuples in [0, 1]
    max_seconds: float = 20 * 60.0


def parse_fps(text: str) -> float:
    """'25', '29.97', '30000/1001' -> float."""
    try:
        v = float(Fraction(text)) if "/" in str(text) else float(text)
    except (ValueError, ZeroDivisionError):
        raise AngieInputError(f"--fps '{text}' is not a frame rate; give e.g. 25, 29.97 or 30000/1001") from None
    if not (1.0 <= v <= 240.0) or not math.isfinite(v):
        raise AngieInputError(f"--fps {text} is outside 1..240 frames per second")
    return v


def resolve_device(name: str) -> torch.device:
    if name in ("auto", None):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise AngieInputError("device 'cuda' was asked for but torch sees no CUDA GPU; "
                              "choose 'auto' or 'cpu'")
    if name not in ("cpu", "cuda"):
        raise AngieInputError(f"device '{name}' is not one of auto, cpu, cuda")
    return torch.device(name)


# --- motion ----------------------------------------------------------------------------

@dataclass
class Motion:
    """Region trajectories at the native rate: mu (T, K, 2), Lp (T, K, 3), torch."""
    mu: torch.Tensor
    Lp: torch.Tensor
    codes_mu: torch.Tensor | None = None
    codes_L: torch.Tensor | None = None


def audio_frames_needed(n_out: int, fps: float) -> int:
    """Native (25 fps) frames needed to cover output frames 0..n_out-1 (with one to
    interpolate towards at the end)."""
    t_last = (n_out - 1) / fps
    return int(math.floor(t_last * NATIVE_FPS + 1e-9)) + 2


def features_for(wave: np.ndarray, n_native: int, cfg):
    """MFCC windows (n_native, 28, 12) and onset features pooled to codes (n_codes, D)."""
    need = int(math.ceil(n_native / NATIVE_FPS * cfg.audio.sample_rate)) + cfg.audio.onset_hop
    if wave.shape[0] < need:
        wave = np.concatenate([wave, np.zeros(need - wave.shape[0], np.float32)])
    feats = audio_mod.extract(wave, n_native, NATIVE_FPS, cfg.audio)
    onset_codes = audio_mod.pool_to_codes(feats.onset, cfg.vq.downsample)
    return feats.mfcc, onset_codes


@torch.inference_mode()
def predict_motion(model, mfcc: np.ndarray, onset_codes: np.ndarray, mu0: torch.Tensor,
                   Lp0: torch.Tensor, opts: GenerateOptions, codes=None) -> Motion:
    """The motion of the paper: GPT codes -> VQ decoder -> cumulative sum from the
    reference regions (mu0 (K,2), Lp0 (K,3)) -> + refinement residuals.

    `codes` = (codes_mu, codes_L) replaces the GPT (ablations, ground truth)."""
    from .regions import from_deltas, positive_L
    dev = mu0.device
    K = model.cfg.num_regions
    n_native = mfcc.shape[0]
    if codes is None:
        onset = torch.from_numpy(np.ascontiguousarray(onset_codes)).float().to(dev)[None]
        n_codes = onset.shape[1]
        first_mu, first_L = model.vq.rest_codes(1)
        gen = torch.Generator(device="cpu").manual_seed(int(opts.seed))
        codes_mu, codes_L = model.gpt.generate(
            onset, first_mu.to(dev).reshape(1), first_L.to(dev).reshape(1),
            temperature=opts.temperature, top_k=opts.top_k,
            greedy=(opts.sampling == "top1"), generator=gen)
        codes_mu, codes_L = codes_mu[:, :n_codes], codes_L[:, :n_codes]
    else:
        codes_mu, codes_L = (c.to(dev) for c in codes)
    d_mu, d_L = model.vq.decode_codes(codes_mu, codes_L)          # (1, 2K, T), (1, 3K, T)
    T = d_mu.shape[-1]
    d_mu = d_mu.transpose(1, 2).reshape(1, T, K, 2)
    d_L = d_L.transpose(1, 2).reshape(1, T, K, 3)
    if T < n_native:  # pad by holding still
        pad = n_native - T
        d_mu = torch.cat([d_mu, d_mu.new_zeros(1, pad, K, 2)], 1)
        d_L = torch.cat([d_L, d_L.new_zeros(1, pad, K, 3)], 1)
    d_mu, d_L = d_mu[:, :n_native], d_L[:, :n_native]
    mu, Lp = from_deltas(d_mu, d_L, mu0[None], Lp0[None])
    if opts.refine:
        m = torch.from_numpy(np.ascontiguousarray(mfcc)).float().to(dev)[None]
        res = model.refine(m)                                       # (1, T, K, 5)
        mu = mu + res[..., :2]
        Lp = Lp + res[..., 2:]
    Lp = positive_L(Lp)
    return Motion(mu[0], Lp[0], codes_mu[0], codes_L[0])


def resample_motion(motion: Motion, n_out: int, fps: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Frame n of the output shows the motion of time n / fps (linear interpolation
    between native frames; a convex combination keeps L's diagonal positive)."""
    T = motion.mu.shape[0]
    pos = torch.arange(n_out, dtype=torch.float64) * (NATIVE_FPS / fps)
    pos = pos.clamp(0, T - 1)
    i0 = pos.floor().long().clamp(max=T - 1)
    i1 = (i0 + 1).clamp(max=T - 1)
    w = (pos - i0.double()).float().to(motion.mu.device)[:, None, None]
    i0, i1 = i0.to(motion.mu.device), i1.to(motion.mu.device)
    mu = motion.mu[i0] * (1 - w) + motion.mu[i1] * w
    Lp = motion.Lp[i0] * (1 - w) + motion.Lp[i1] * w
    return mu, Lp


# --- frames ----------------------------------------------------------------------------

class FrameRenderer:
    """Renders frames for driving regions against one reference image.

    Everything that depends only on the reference (its regions, the flow predictor's
    source inputs, the generator's encoder features and skips) is computed once here."""

    @torch.inference_mode()
    def __init__(self, model, source: torch.Tensor):
        from .regions import L_to_cov
        self.model = model
        self.source = source
        self.src_regions = model.region_predictor(source)
        self.mu0 = self.src_regions["mu"][0]
        self.Lp0 = self.src_regions["Lp"][0]
        self.flow_prep = model.flow.prepare_source(source, self.src_regions)
        self.encoded = model.generator.encode(source)
        self._L_to_cov = L_to_cov

    @torch.inference_mode()
    def render(self, mu: torch.Tensor, Lp: torch.Tensor) -> torch.Tensor:
        """mu (B, K, 2), Lp (B, K, 3) -> frames (B, 3, H, W) in [0, 1]."""
        driving = {"mu": mu, "cov": self._L_to_cov(Lp)}
        out = self.model.flow.forward_prepared(self.flow_prep, driving)
        return self.model.generator.decode(self.encoded, out["flow"], out["occlusion"])


def regions_to_pixels(mu: torch.Tensor, cov: torch.Tensor, width: int, height: int):
    """Grid coordinates in [-1, 1] to continuous pixel coordinates (origin at the top-left
    corner of the image, pixel (c, r) covering [c, c+1) x [r, r+1))."""
    scale = torch.tensor([width / 2.0, height / 2.0], dtype=mu.dtype, device=mu.device)
    mu_px = (mu + 1.0) * scale
    cov_px = cov * (scale[:, None] * scale[None, :])
    return mu_px, cov_px


class RegionsFile:
    """regions.json, written frame by frame (memory does not grow with the audio)."""

    def __init__(self, path, fps, n_frames, width, height, num_regions):
        self.f = open(path, "w", encoding="utf-8")
        head = {"format": "angie-regions", "version": 1, "fps": fps, "n_frames": n_frames,
                "width": width, "height": height, "num_regions": num_regions,
                "coordinates": "pixels; origin top-left corner; x right, y down; "
                               "pixel (c, r) covers [c, c+1) x [r, r+1)"}
        self.f.write(json.dumps(head)[:-1] + ', "frames": [\n')
        self.n = 0

    def add(self, mu_px: np.ndarray, cov_px: np.ndarray) -> None:
        rec = {"mu": np.round(mu_px, 4).tolist(), "cov": np.round(cov_px, 4).tolist()}
        self.f.write(("" if self.n == 0 else ",\n") + json.dumps(rec))
        self.n += 1

    def close(self) -> None:
        self.f.write("\n]}\n")
        self.f.close()


def default_batch(device: torch.device) -> int:
    return 16 if device.type == "cuda" else 4


def run_job(audio_path, image_path, model_path, out_dir, opts: GenerateOptions,
            progress=None, cancel: threading.Event | None = None) -> dict:
    """The whole job: writes out_dir/frames, out_dir/overlay, out_dir/regions.json.

    out_dir is swapped in only when complete; on any failure or cancel the previous
    out_dir is untouched.  `progress(stage, done, total)` is called as work advances."""
    from .images import load_reference
    from .models.angie import load_model
    from .overlay import draw_regions
    from .regions import L_to_cov
    from .writer import OutputDir, SequenceWriter

    report = progress or (lambda *a: None)
    if opts.fmt not in ("png", "exr"):
        raise AngieInputError(f"format '{opts.fmt}' is not png or exr")
    if opts.sampling not in ("top1", "sample"):
        raise AngieInputError(f"sampling '{opts.sampling}' is not top1 or sample")
    device = resolve_device(opts.device)
    torch.manual_seed(opts.seed)

    report("load", 0, 1)
    model = load_model(model_path, device=device)
    cfg = model.cfg
    wave = audio_mod.load_audio(audio_path, cfg.audio.sample_rate, max_seconds=opts.max_seconds)
    duration = audio_mod.audio_duration(wave, cfg.audio.sample_rate)
    n_out = int(opts.frames) if opts.frames else audio_mod.n_video_frames(duration, opts.fps)
    if n_out < 1:
        raise AngieInputError(f"--frames {opts.frames} must be at least 1")
    if n_out / opts.fps > opts.max_seconds:
        raise AngieInputError(f"{n_out} frames at {opts.fps:g} fps is longer than the limit of "
                              f"{opts.max_seconds:g} s; split the audio")
    source, _framing = load_reference(image_path, cfg.image_size)
    source = source.to(device)

    report("features", 0, 1)
    n_native = audio_frames_needed(n_out, opts.fps)
    mfcc, onset_codes = features_for(wave, n_native, cfg)
    del wave
    report("motion", 0, 1)
    renderer = FrameRenderer(model, source)
    motion = predict_motion(model, mfcc, onset_codes, renderer.mu0, renderer.Lp0, opts)
    mu_all, Lp_all = resample_motion(motion, n_out, opts.fps)

    S = cfg.image_size
    K = cfg.num_regions
    batch = opts.batch_size or default_batch(device)
    t0 = time.monotonic()
    with OutputDir(out_dir) as job:
        frames_w = SequenceWriter(os.path.join(job.path, "frames"), opts.fmt)
        overlay_w = SequenceWriter(os.path.join(job.path, "overlay"), opts.fmt) if opts.overlay else None
        regions = RegionsFile(os.path.join(job.path, "regions.json"), opts.fps, n_out, S, S, K)
        pending: deque = deque()
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="angie-writer") as pool:
            for start in range(0, n_out, batch):
                if cancel is not None and cancel.is_set():
                    raise AngieCancelled()
                mu_b, Lp_b = mu_all[start:start + batch], Lp_all[start:start + batch]
                imgs = renderer.render(mu_b, Lp_b)
                imgs = imgs.permute(0, 2, 3, 1).float().cpu().numpy()
                mu_px, cov_px = regions_to_pixels(mu_b.float(), L_to_cov(Lp_b).float(), S, S)
                mu_px, cov_px = mu_px.cpu().numpy(), cov_px.cpu().numpy()
                for j in range(imgs.shape[0]):
                    regions.add(mu_px[j], cov_px[j])
                # writing overlaps the next batch; at most two batches are in flight
                pending.append(pool.submit(_write_batch, frames_w, overlay_w, draw_regions, start,
                                           imgs, mu_px, cov_px, opts))
                while len(pending) > 2:
                    pending.popleft().result()
                done = min(start + batch, n_out)
                report("frames", done, n_out, time.monotonic() - t0)
            while pending:
                pending.popleft().result()
        regions.close()
        job.commit()
    return {"out": os.path.abspath(out_dir), "frames": n_out, "fps": opts.fps,
            "width": S, "height": S, "seconds": time.monotonic() - t0}


def _write_batch(frames_w, overlay_w, draw_regions, start, imgs, mu_px, cov_px, opts):
    for j in range(imgs.shape[0]):
        frames_w.write(start + j + 1, imgs[j])
        if overlay_w is not None:
            ov = draw_regions(mu_px[j], cov_px[j], imgs.shape[2], imgs.shape[1],
                              colors=opts.overlay_colors, line_width=opts.overlay_width,
                              labels=opts.overlay_labels)
            overlay_w.write(start + j + 1, ov)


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
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--no-refine", dest="refine", action="store_false", help="skip the motion refinement")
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
                           batch_size=a.batch_size, refine=a.refine, fmt=a.fmt, overlay=a.overlay,
                           overlay_width=a.overlay_width, overlay_labels=a.overlay_labels,
                           overlay_colors=_parse_colors(a.overlay_colors), max_seconds=a.max_seconds)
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
