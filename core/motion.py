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


#: native frames per block of the motion stage (VQ decoder, drift-anchored sum,
#: refinement, a multiple of the 8 frames of a code): a job of at most MOTION_BLOCK
#: frames (5 min 28 s at 25 fps) is one block; longer jobs hold one block's temporaries
#: at a time, and the refinement's per-frame features and states (MotionRefiner.forward_blocked)
MOTION_BLOCK = 8192
#: codes of context the VQ decoder reads on each side of a block (its three k3
#: convolutions after x2 upsampling see less than 2 codes either way)
VQ_MARGIN = 4


def _windows(mfcc, a: int, b: int) -> np.ndarray:
    """MFCC windows of native frames a..b-1 from an array or an audio.MfccWindows."""
    return mfcc.rows(a, b) if isinstance(mfcc, audio_mod.MfccWindows) else np.asarray(mfcc[a:b])


@torch.inference_mode()
def predict_motion(model, mfcc, onset_codes: np.ndarray, mu0: torch.Tensor,
                   Lp0: torch.Tensor, opts: GenerateOptions, codes=None,
                   ref_condition: bool = True, block: int | None = None) -> Motion:
    """The motion of the paper: GPT codes -> VQ decoder -> cumulative sum from the
    reference regions (mu0 (K,2), Lp0 (K,3)) -> + refinement residuals.  mfcc: the
    windows (n_native, 28, 12), an array or an audio.MfccWindows.

    `codes` = (codes_mu, codes_L) replaces the GPT (ablations, ground truth);
    ref_condition=False gives the GPT the mean reference instead of mu0, Lp0 (ablation).
    Beyond `block` (default MOTION_BLOCK) frames the VQ decoder, the sum and the
    refinement run block by block, the same numbers as one block within float error."""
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
    decay = anchor_decay(drift_anchor(model.cfg, opts), NATIVE_FPS)
    block = int(block or MOTION_BLOCK)
    block = max(8, block // 8 * 8)
    if n_native > block:
        mu, Lp = _blocked_motion(model, mfcc, codes_mu, codes_L, mu0, Lp0, opts, decay, block)
        return Motion(mu, Lp, codes_mu[0], codes_L[0])
    d_mu, d_L = model.vq.decode_codes(codes_mu, codes_L)          # (1, 2K, T), (1, 3K, T)
    T = d_mu.shape[-1]
    d_mu = d_mu.transpose(1, 2).reshape(1, T, K, 2)
    d_L = d_L.transpose(1, 2).reshape(1, T, K, 3)
    if T < n_native:  # pad by holding still
        pad = n_native - T
        d_mu = torch.cat([d_mu, d_mu.new_zeros(1, pad, K, 2)], 1)
        d_L = torch.cat([d_L, d_L.new_zeros(1, pad, K, 3)], 1)
    d_mu, d_L = d_mu[:, :n_native], d_L[:, :n_native]
    mu, Lp = from_deltas(d_mu, d_L, mu0[None], Lp0[None], decay=decay)
    if opts.refine:
        m = torch.from_numpy(np.require(_windows(mfcc, 0, n_native), np.float32, ['C', 'W'])).to(dev)[None]
        res = model.refine(m, chunk=REFINE_CHUNK)                   # (1, T, K, 5)
        mu = mu + res[..., :2]
        Lp = Lp + res[..., 2:]
    Lp = positive_L(Lp)
    return Motion(mu[0], Lp[0], codes_mu[0], codes_L[0])


def _blocked_motion(model, mfcc, codes_mu, codes_L, mu0, Lp0, opts, decay: float, block: int):
    """predict_motion's VQ decoding, sum and refinement, `block` native frames at a time:
    the decoder reads VQ_MARGIN codes beyond each side; the drift-anchored sum and the
    refinement's BiLSTM carry their states from block to block (the same recurrences).
    -> (mu (T, K, 2), Lp (T, K, 3))."""
    from .regions import positive_L
    dev = mu0.device
    K = model.cfg.num_regions
    n_native = mfcc.shape[0]
    n_codes = codes_mu.shape[1]
    ds = model.vq.downsample
    mu_out = torch.empty(n_native, K, 2, device=dev)
    Lp_out = torch.empty(n_native, K, 3, device=dev)
    y_mu = y_L = None                       # the sum's state after the previous block
    res_all = None
    if opts.refine:
        def rows(a, b):
            return torch.from_numpy(np.require(_windows(mfcc, a, b), np.float32, ['C', 'W'])).to(dev)[None]
        res_all = model.refine.forward_blocked(rows, n_native, block, chunk=REFINE_CHUNK)[0]
    for a in range(0, n_native, block):
        b = min(n_native, a + block)
        # deltas of frames a..b-1 (zero past the codes: hold still)
        c0, c1 = max(0, a // ds - VQ_MARGIN), min(n_codes, -(-b // ds) + VQ_MARGIN)
        d_mu = torch.zeros(1, b - a, K, 2, device=dev)
        d_L = torch.zeros(1, b - a, K, 3, device=dev)
        if c1 > c0 and c1 * ds > a:
            dm, dl = model.vq.decode_codes(codes_mu[:, c0:c1], codes_L[:, c0:c1])
            T = dm.shape[-1]
            dm = dm.transpose(1, 2).reshape(1, T, K, 2)
            dl = dl.transpose(1, 2).reshape(1, T, K, 3)
            f0, f1 = a - c0 * ds, min(b - a, c0 * ds + T - a)
            d_mu[:, :f1] = dm[:, f0:f0 + f1]
            d_L[:, :f1] = dl[:, f0:f0 + f1]
        if a == 0:                           # d[:, 0] is ignored (from_deltas)
            d_mu[:, 0] = 0
            d_L[:, 0] = 0
        mu, y_mu = _integrate(d_mu, mu0[None], decay, y_mu)
        Lp, y_L = _integrate(d_L, Lp0[None], decay, y_L)
        if res_all is not None:
            res = res_all[None, a:b]
            mu = mu + res[..., :2]
            Lp = Lp + res[..., 2:]
        mu_out[a:b] = mu[0]
        Lp_out[a:b] = positive_L(Lp)[0]
    return mu_out, Lp_out


def _integrate(steps: torch.Tensor, x0: torch.Tensor, decay: float, y):
    """regions.from_deltas's sum over one block of steps (1, n, K, c), from the state y
    (1, K, c) left by the previous block (None: the start) -> (x (1, n, K, c), state)."""
    if decay >= 1.0:
        s = torch.cumsum(steps, dim=1)
        if y is not None:
            s = s + y.unsqueeze(1)
        return x0.unsqueeze(1) + s, s[:, -1]
    y = torch.zeros_like(steps[:, 0]) if y is None else y
    out = []
    for j in range(steps.shape[1]):
        y = decay * y + steps[:, j]
        out.append(y)
    return x0.unsqueeze(1) + torch.stack(out, dim=1), y


#: frames of the refiner's per-frame audio encoder run at once (MotionRefiner.forward)
REFINE_CHUNK = 256
#: output frames resampled at a time (resample_motion)
_RESAMPLE_BLOCK = 1 << 14


def resample_motion(motion: Motion, n_out: int, fps: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Frame n of the output shows the motion of time n / fps (linear interpolation
    between native frames; a convex combination keeps L's diagonal positive).  In
    blocks of output frames, frame by frame the same numbers."""
    T = motion.mu.shape[0]
    dev = motion.mu.device
    mu = torch.empty((n_out,) + tuple(motion.mu.shape[1:]), dtype=motion.mu.dtype, device=dev)
    Lp = torch.empty((n_out,) + tuple(motion.Lp.shape[1:]), dtype=motion.Lp.dtype, device=dev)
    for a in range(0, n_out, _RESAMPLE_BLOCK):
        b = min(n_out, a + _RESAMPLE_BLOCK)
        pos = torch.arange(a, b, dtype=torch.float64) * (NATIVE_FPS / fps)
        pos = pos.clamp(0, T - 1)
        i0 = pos.floor().long().clamp(max=T - 1)
        i1 = (i0 + 1).clamp(max=T - 1)
        w = (pos - i0.double()).float().to(dev)[:, None, None]
        i0, i1 = i0.to(dev), i1.to(dev)
        mu[a:b] = motion.mu[i0] * (1 - w) + motion.mu[i1] * w
        Lp[a:b] = motion.Lp[i0] * (1 - w) + motion.Lp[i1] * w
    return mu, Lp


# --- the worker process -----------------------------------------------------------------
