"""Motion: speech features + the reference's regions -> region trajectories.

The paper's inference (section 3): the Co-Speech GPT picks d_mu and d_L codes from
the onset features and the reference regions, the VQ decoder turns them into deltas,
their cumulative sum from the reference regions (with the drift anchor the refiner was
trained against) is the motion pattern, and the refinement network adds per-frame
residuals from the MFCC.  `resample_motion` maps the native rate to the output rate.
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import numpy as np
import torch

from . import audio as audio_mod
from .errors import AngieInputError
from .framerate import NATIVE_FPS
from .options import GenerateOptions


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


def output_frames(duration_s: float, fps: float, frames: int | None = None) -> int:
    """The output frames of a job: `frames` when forced, else those that cover the audio
    (frame n shows time n / fps)."""
    return int(frames) if frames else audio_mod.n_video_frames(duration_s, fps)


#: torch threads for the GPT's code-by-code generation on the CPU.  Each step is a few
#: tokens through every layer: small matrix-vector work bound by memory and dispatch,
#: where a second thread only adds synchronisation (measured on 2 cores: `tiny` 20%
#: faster with one thread, `paper` 0-10% faster).
GPT_CPU_THREADS = 1


@contextlib.contextmanager
def gpt_threads(device):
    if device.type != "cpu" or torch.get_num_threads() <= GPT_CPU_THREADS:
        yield
        return
    was = torch.get_num_threads()
    torch.set_num_threads(GPT_CPU_THREADS)
    try:
        yield
    finally:
        torch.set_num_threads(was)


def drift_anchor(cfg, opts: GenerateOptions) -> float:
    """The drift anchor of a job: the model's own, or another one without refinement (the
    refiner's residuals belong to the pattern it was trained against)."""
    trained = float(cfg.refine.anchor_s)
    if opts.anchor_s is None or float(opts.anchor_s) == trained:
        return trained
    if opts.refine:
        raise AngieInputError(f"--anchor-s {opts.anchor_s:g} differs from the model's drift anchor "
                              f"({trained:g} s), which its refinement was trained against; leave "
                              "--anchor-s out, or add --no-refine to try another anchor")
    return float(opts.anchor_s)


@torch.inference_mode()
def predict_motion(model, mfcc: np.ndarray, onset_codes: np.ndarray, mu0: torch.Tensor,
                   Lp0: torch.Tensor, opts: GenerateOptions, codes=None,
                   ref_condition: bool = True) -> Motion:
    """The motion of the paper: GPT codes -> VQ decoder -> cumulative sum from the
    reference regions (mu0 (K,2), Lp0 (K,3)) -> + refinement residuals.

    `codes` = (codes_mu, codes_L) replaces the GPT (ablations, ground truth);
    ref_condition=False gives the GPT the mean reference instead of mu0, Lp0 (ablation)."""
    from .regions import anchor_decay, from_deltas, positive_L
    dev = mu0.device
    K = model.cfg.num_regions
    n_native = mfcc.shape[0]
    if codes is None:
        onset = torch.from_numpy(np.require(onset_codes, np.float32, ['C', 'W'])).to(dev)[None]
        n_codes = onset.shape[1]
        gen = torch.Generator(device="cpu").manual_seed(int(opts.seed))
        with gpt_threads(dev):
            codes_mu, codes_L = model.gpt.generate(
                onset, temperature=opts.temperature, top_k=opts.top_k,
                greedy=(opts.sampling == "top1"), generator=gen,
                ref=torch.cat([mu0, Lp0], -1)[None] if ref_condition else None)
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
    decay = anchor_decay(drift_anchor(model.cfg, opts), NATIVE_FPS)
    mu, Lp = from_deltas(d_mu, d_L, mu0[None], Lp0[None], decay=decay)
    if opts.refine:
        m = torch.from_numpy(np.require(mfcc, np.float32, ['C', 'W'])).to(dev)[None]   # a copy only if read-only
        res = model.refine(m, chunk=REFINE_CHUNK)                   # (1, T, K, 5)
        mu = mu + res[..., :2]
        Lp = Lp + res[..., 2:]
    Lp = positive_L(Lp)
    return Motion(mu[0], Lp[0], codes_mu[0], codes_L[0])


#: frames of the refiner's per-frame audio encoder run at once (MotionRefiner.forward)
REFINE_CHUNK = 256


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


# --- the worker process -----------------------------------------------------------------
