"""Inference: speech + one reference image + a trained model -> frames and regions.

The steps follow the paper (section 3):
1. audio features at the model's native 25 fps: MFCC windows (28 x 12 per frame) and
   onset features pooled to the code rate (one code per 8 frames);
2. the reference image's regions (mu, L) by the motion estimator, once per job;
3. the Co-Speech GPT picks d_mu and d_L codes from the onset features and the
   reference regions (top-1 as in the paper, or seeded sampling), the first code
   included (it follows the GPT's start token); the motion starts at the reference
   pose, since the deltas are summed from it;
4. the VQ decoder turns codes into d_mu, d_L; a cumulative sum from the reference
   regions gives the motion pattern; the refinement network adds per-frame residuals
   from the MFCC (the rhythmic part);
5. the motion is resampled from 25 fps to the requested rate (frame n shows time
   n / fps) and every frame is rendered by the flow predictor and generator against
   the reference, whose encoder features are computed once.
Frames stream to disk in batches; memory does not grow with the audio.

Speed (see `python -m core bench`): everything that depends only on the reference is
computed once per job (`FrameRenderer`); the audio is decoded and its features computed
in a thread while the model and the reference load; frames go through the networks in
batches (`default_batch`), under `torch.inference_mode`, fp32 on the CPU (half or bf16
autocast on a GPU); the overlay, the frame files and regions.json are written by one
writer thread from a bounded queue, so the networks never wait for the disk while
memory stays bounded.  On the CPU a batch gives exactly the frames of rendering frame
by frame (`BatchInvariance`), so the batch size never changes a result.
`setup_worker()` is what the worker process does once: all cores for torch, and no
page-fault churn from the allocator.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import queue
import signal
import sys
import threading
import time
import weakref
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
import torch

from . import audio as audio_mod
from .errors import AngieCancelled, AngieInputError
from .regions import ANCHOR_S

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
    anchor_s: float = ANCHOR_S          # drift anchor time constant (s); 0 = the paper's plain sum
    fmt: str = "png"                    # "png" (sRGB 8-bit) or "exr" (half, scene-linear)
    overlay: bool = True
    overlay_width: float = 2.0
    overlay_labels: bool = False
    overlay_colors: list | None = None  # K (r, g, b, a) tuples in [0, 1]
    max_seconds: float = 20 * 60.0
    precision: str = "auto"             # "auto" (fp32 on the CPU, bf16/fp16 on a GPU), "fp32", "bf16", "fp16"
    watermark: bool = True              # invisible mark in the frames' pixels (metadata is always written)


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


def output_frames(duration_s: float, fps: float, frames: int | None = None) -> int:
    """The output frames of a job: `frames` when forced, else those that cover the audio
    (frame n shows time n / fps)."""
    return int(frames) if frames else audio_mod.n_video_frames(duration_s, fps)


def features_for(wave: np.ndarray, n_native: int, cfg):
    """MFCC windows (n_native, 28, 12) and onset features pooled to codes (n_codes, D)."""
    need = int(math.ceil(n_native / NATIVE_FPS * cfg.audio.sample_rate)) + cfg.audio.onset_hop
    if wave.shape[0] < need:
        wave = np.concatenate([wave, np.zeros(need - wave.shape[0], np.float32)])
    feats = audio_mod.extract(wave, n_native, NATIVE_FPS, cfg.audio)
    onset_codes = audio_mod.pool_to_codes(feats.onset, cfg.vq.downsample)
    return feats.mfcc, onset_codes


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
    decay = anchor_decay(opts.anchor_s, NATIVE_FPS)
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

def cpu_cores() -> int:
    """The number of cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


_LIBC = None


def _libc():
    global _LIBC
    if _LIBC is None:
        _LIBC = False
        if sys.platform.startswith("linux"):
            try:
                import ctypes
                import ctypes.util
                lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
                if hasattr(lib, "mallopt") and hasattr(lib, "malloc_trim"):     # glibc
                    _LIBC = lib
            except OSError:
                pass
    return _LIBC


def release_memory() -> None:
    """Give the allocator's free memory back to the system (glibc's malloc_trim): called
    after the stages whose temporaries grow with the audio, since `tune_allocator` keeps
    freed blocks otherwise."""
    lib = _libc()
    if lib:
        lib.malloc_trim(0)


def tune_allocator() -> bool:
    """glibc only: serve large blocks from the heap and keep freed blocks for reuse.

    By default every block over 128 KB (rising to at most 32 MB) is a fresh mmap that
    the kernel zero-fills page by page on first touch and unmaps when freed, so at
    256 x 256 every frame costs some 80 000 page faults (measured: about 5% of the CPU
    time of the networks).  With a 1 GB mmap threshold and no trimming the blocks of one
    batch are reused by the next and the resident size stays at the peak of one batch.
    Nothing changes numerically.  Returns whether the allocator took the settings."""
    import ctypes
    lib = _libc()
    if not lib:
        return False
    for limit in (1 << 30, 32 << 20):
        if lib.mallopt(_M_MMAP_THRESHOLD, ctypes.c_int(limit)):
            lib.mallopt(_M_TRIM_THRESHOLD, ctypes.c_int(limit))
            return True
    return False


def setup_worker(threads: int | None = None) -> dict:
    """What a worker process does once before a job: torch's intra-op threads on every
    core it may use (or `threads`, or $ANGIE_THREADS) and `tune_allocator`.  The
    command line (`python -m core infer|bench`) also asks OpenMP to let idle threads
    sleep (OMP_WAIT_POLICY=PASSIVE, see cli.py) so a busy machine does not make the
    threads spin against each other.  Returns what was set."""
    n = int(threads or 0) or int(os.environ.get("ANGIE_THREADS", "0") or 0) or cpu_cores()
    torch.set_num_threads(n)
    return {"threads": n, "allocator_tuned": tune_allocator(),
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "")}


# --- frames ----------------------------------------------------------------------------

class BatchInvariance:
    """Makes a batch of frames come out bit for bit as rendering them one by one would.

    torch runs a 3 x 3 convolution of one sample with a small input (at most 20480
    values: the deep, small feature maps of the hourglasses and tiny's bottleneck) with
    its native im2col + GEMM kernel, and a batch with oneDNN, which sums in another
    order: batched frames would differ from frame-by-frame frames in the last bits (up
    to 2e-5 after the generator).  Inside `active()` every Conv2d of the given networks
    checks once per input shape, bit for bit against its first sample alone, which way
    of running the batch agrees: oneDNN as usual (most layers, most of the FLOPs), else
    the native kernel on the whole batch (it loops over the samples, with the threads
    over the batch), else sample by sample.  The check costs one sample's convolution per
    layer and shape, once per process (the verdicts are kept per module).  Used on the
    CPU only (GPU kernels make no such promise anyway)."""

    _verdicts: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
    BATCHED, NATIVE, PER_SAMPLE = "batched", "native", "per-sample"

    def __init__(self, *modules):
        self.convs = [m for mod in modules for m in mod.modules() if isinstance(m, torch.nn.Conv2d)]

    @contextlib.contextmanager
    def active(self):
        patched = []
        try:
            for conv in self.convs:
                if "forward" not in conv.__dict__:
                    conv.forward = self._forward_for(conv)   # an instance attribute shadows the method
                    patched.append(conv)
            yield self
        finally:
            for conv in patched:
                conv.__dict__.pop("forward", None)

    @staticmethod
    def _native(fn, *args):
        set_flag = getattr(torch._C, "_set_mkldnn_enabled", None)
        if set_flag is None:                 # no switch: the per-sample verdict is taken instead
            raise RuntimeError("no oneDNN switch")
        was = torch._C._get_mkldnn_enabled()
        set_flag(False)
        try:
            return fn(*args)
        finally:
            set_flag(was)

    @classmethod
    def _forward_for(cls, conv):
        base = type(conv).forward
        seen = cls._verdicts.setdefault(conv, {})

        def per_sample(x, first=None):
            outs = [base(conv, x[:1]) if first is None else first]
            return torch.cat(outs + [base(conv, x[i:i + 1]) for i in range(1, x.shape[0])])

        def forward(x):
            if x.shape[0] == 1 or x.dim() != 4:
                return base(conv, x)
            key = (tuple(x.shape), x.dtype, x.device.type, x.is_contiguous(), torch.get_num_threads())
            verdict = seen.get(key)
            if verdict == cls.BATCHED:
                return base(conv, x)
            if verdict == cls.NATIVE:
                return cls._native(base, conv, x)
            if verdict == cls.PER_SAMPLE:
                return per_sample(x)
            first = base(conv, x[:1])
            out = base(conv, x)
            if torch.equal(out[:1], first):
                seen[key] = cls.BATCHED
                return out
            try:
                out = cls._native(base, conv, x)
                if torch.equal(out[:1], first):
                    seen[key] = cls.NATIVE
                    return out
            except RuntimeError:
                pass
            seen[key] = cls.PER_SAMPLE
            return per_sample(x, first)
        return forward

    def verdicts(self) -> dict:
        """How many (layer, input shape) pairs run which way (for the benchmark)."""
        out = {self.BATCHED: 0, self.NATIVE: 0, self.PER_SAMPLE: 0}
        for c in self.convs:
            for v in self._verdicts.get(c, {}).values():
                out[v] += 1
        return out


def autocast_dtype(device: torch.device, precision: str = "auto"):
    """None for fp32, else the autocast dtype: "auto" is fp32 on the CPU (nothing else
    gives the same frames there) and bf16 (fp16 where bf16 is not supported) on a GPU."""
    if precision in ("fp32", None):
        return None
    if precision == "bf16":
        return torch.bfloat16
    if precision == "fp16":
        return torch.float16
    if precision != "auto":
        raise AngieInputError(f"precision '{precision}' is not one of auto, fp32, bf16, fp16")
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return None


class FrameRenderer:
    """Renders frames for driving regions against one reference image.

    Everything that depends only on the reference (its regions, the flow predictor's
    source inputs: downscaled image, affines and Gaussians; the generator's encoder
    features and skips) is computed once here; `render` runs only the per-frame part.
    Everything it runs, it runs in the blocks' inference forms (folded BatchNorm, phase
    up blocks: models.hourglass.inference_forms)."""

    @torch.inference_mode()
    def __init__(self, model, source: torch.Tensor, precision: str = "auto"):
        from .models.hourglass import inference_forms
        from .regions import L_to_cov
        self.model = model
        self.source = source
        self.device = source.device
        self.amp_dtype = autocast_dtype(self.device, precision)
        with inference_forms():
            self.src_regions = model.region_predictor(source)
            self.mu0 = self.src_regions["mu"][0]
            self.Lp0 = self.src_regions["Lp"][0]
            self.flow_prep = model.flow.prepare_source(source, self.src_regions)
            self.encoded = model.generator.encode(source)
        if self.device.type == "cpu":
            # the generator only warps these (grid_sample), and torch's CPU grid_sample
            # gathers a channels-last input's taps from contiguous memory: the same values,
            # its usual contiguous output, in about 3/4 of the time (2 frames at 256 px:
            # 64 ch 44 -> 34 ms, 256 ch at 64 px 17 -> 10 ms)
            self.encoded = [f.contiguous(memory_format=torch.channels_last) for f in self.encoded]
        self._L_to_cov = L_to_cov
        self.invariance = (BatchInvariance(model.flow, model.generator)
                           if self.device.type == "cpu" and self.amp_dtype is None else None)

    def _context(self):
        from .models.hourglass import inference_forms
        stack = contextlib.ExitStack()
        stack.enter_context(inference_forms())
        if self.invariance is not None:
            stack.enter_context(self.invariance.active())
        if self.amp_dtype is not None:
            stack.enter_context(torch.autocast(self.device.type, dtype=self.amp_dtype))
        return stack

    @torch.inference_mode()
    def predict_flow(self, mu: torch.Tensor, Lp: torch.Tensor) -> dict:
        """mu (B, K, 2), Lp (B, K, 3) -> the flow predictor's dict (flow, mask, occlusion)."""
        flow = self.model.flow
        driving = {"mu": mu, "cov": self._L_to_cov(Lp)}
        with self._context():
            if self.invariance is None or mu.shape[0] == 1:
                return flow.forward_prepared(self.flow_prep, driving)
            # the per-region affines go through vectorised sin/cos/atan2/sqrt, whose last
            # bits depend on where a value falls in the vector: computed frame by frame
            cov = driving["cov"]
            motions = torch.cat([flow.sparse_motions(self.flow_prep, {"mu": mu[i:i + 1], "cov": cov[i:i + 1]})
                                 for i in range(mu.shape[0])])
            return flow.forward_motions(self.flow_prep, driving, motions)

    @torch.inference_mode()
    def generate(self, flow_out: dict) -> torch.Tensor:
        """The flow predictor's dict -> frames (B, 3, H, W) float32 in [0, 1]."""
        with self._context():
            out = self.model.generator.decode(self.encoded, flow_out["flow"], flow_out["occlusion"])
        return out.float()

    @torch.inference_mode()
    def render(self, mu: torch.Tensor, Lp: torch.Tensor) -> torch.Tensor:
        """mu (B, K, 2), Lp (B, K, 3) -> frames (B, 3, H, W) in [0, 1]."""
        return self.generate(self.predict_flow(mu, Lp))


def regions_to_pixels(mu: torch.Tensor, cov: torch.Tensor, width: int, height: int):
    """Grid coordinates in [-1, 1] to continuous pixel coordinates (origin at the top-left
    corner of the image, pixel (c, r) covering [c, c+1) x [r, r+1))."""
    scale = torch.tensor([width / 2.0, height / 2.0], dtype=mu.dtype, device=mu.device)
    mu_px = (mu + 1.0) * scale
    cov_px = cov * (scale[:, None] * scale[None, :])
    return mu_px, cov_px


class RegionsFile:
    """regions.json, written frame by frame (memory does not grow with the audio).
    An OSError (disk full, ...) becomes the writer's one-line AngieInputError."""

    def __init__(self, path, fps, n_frames, width, height, num_regions):
        self.path = os.fspath(path)
        self.f = self._io(open, self.path, "w", encoding="utf-8")
        head = {"format": "angie-regions", "version": 1, "fps": fps, "n_frames": n_frames,
                "width": width, "height": height, "num_regions": num_regions,
                "coordinates": "pixels; origin top-left corner; x right, y down; "
                               "pixel (c, r) covers [c, c+1) x [r, r+1)"}
        self._io(self.f.write, json.dumps(head)[:-1] + ', "frames": [\n')
        self.n = 0

    def _io(self, fn, *args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except OSError as e:
            from .writer import _os_error_message
            raise AngieInputError(_os_error_message(e, "regions.json", os.path.dirname(self.path))) from None

    def add(self, mu_px: np.ndarray, cov_px: np.ndarray) -> None:
        rec = {"mu": np.round(mu_px, 4).tolist(), "cov": np.round(cov_px, 4).tolist()}
        self._io(self.f.write, ("" if self.n == 0 else ",\n") + json.dumps(rec))
        self.n += 1

    def close(self) -> None:
        self._io(self.f.write, "\n]}\n")
        self._io(self.f.close)

    def discard(self) -> None:
        """Close without finishing the file (the job failed; its folder is deleted)."""
        if not self.f.closed:
            try:
                self.f.close()
            except OSError:     # the flush of a full disk; the first error is the one reported
                pass


def default_batch(device: torch.device, image_size: int | None = None) -> int:
    """Frames per network batch.  GPU: 16.  CPU (measured on 2 cores, CPU time per
    frame): at 64 x 64 a batch of 8 costs 20% less than frame by frame and more gains
    nothing; at 256 x 256 the networks are arithmetic-bound and batches of 1, 2 and 4
    cost the same within 1.5%, so 2 keeps memory low."""
    if device.type == "cuda":
        return 16
    if image_size is not None and image_size > 128:
        return 2
    return 8


class FrameFiles:
    """The files of a job's frames: folder/frames, folder/overlay (opts.overlay) and
    folder/regions.json, written batch by batch in frame order."""

    def __init__(self, folder, opts: GenerateOptions, n_frames: int, width: int, height: int,
                 num_regions: int, provenance: dict | None = None):
        from .overlay import draw_regions
        from .provenance import writer_options
        from .writer import SequenceWriter
        self._draw = draw_regions
        self.opts = opts
        fkw, okw = writer_options(provenance, getattr(opts, "watermark", True), folder)
        self.frames_w = SequenceWriter(os.path.join(folder, "frames"), opts.fmt, **fkw)
        self.overlay_w = SequenceWriter(os.path.join(folder, "overlay"), opts.fmt, **okw) if opts.overlay else None
        self.regions = RegionsFile(os.path.join(folder, "regions.json"), opts.fps, n_frames, width,
                                   height, num_regions)
        self.written = 0

    def write_batch(self, start: int, imgs: np.ndarray, mu_px: np.ndarray, cov_px: np.ndarray) -> None:
        """imgs (B, H, W, 3) float32 in [0, 1] are frames start+1 .. start+B; mu_px
        (B, K, 2) and cov_px (B, K, 2, 2) their regions in pixels."""
        o = self.opts
        h, w = imgs.shape[1:3]
        for j in range(imgs.shape[0]):
            self.regions.add(mu_px[j], cov_px[j])
            self.frames_w.write(start + j + 1, imgs[j])
            if self.overlay_w is not None:
                ov = self._draw(mu_px[j], cov_px[j], w, h, colors=o.overlay_colors,
                                line_width=o.overlay_width, labels=o.overlay_labels)
                self.overlay_w.write(start + j + 1, ov)
            self.written += 1

    def close(self) -> None:
        self.regions.close()

    def discard(self) -> None:
        self.regions.discard()


class FrameWriter:
    """The one writer thread of a job: `FrameFiles.write_batch` in order, from a bounded
    queue of batches (`max_batches`), so rendering overlaps writing and memory stays
    bounded; rendering waits only when the writer is that far behind.  An error in the
    thread (disk full, ...) is raised in the rendering thread by the next `put` or by
    `close`."""

    def __init__(self, files: FrameFiles, max_batches: int = 2):
        self.files = files
        self.q: queue.Queue = queue.Queue(maxsize=max(1, int(max_batches)))
        self.error: BaseException | None = None
        self.busy_s = 0.0
        self._stop = False
        self.thread = threading.Thread(target=self._run, name="angie-writer", daemon=True)
        self.thread.start()

    def put(self, start: int, imgs: np.ndarray, mu_px: np.ndarray, cov_px: np.ndarray) -> None:
        if self.error is not None:
            raise self.error
        self.q.put((start, imgs, mu_px, cov_px))

    def _run(self) -> None:
        while True:
            item = self.q.get()
            if item is None:
                return
            if self.error is not None or self._stop:
                continue                      # drain: the job is failing
            t = time.perf_counter()
            try:
                self.files.write_batch(*item)
            except BaseException as e:        # noqa: BLE001 - handed to the rendering thread
                self.error = e
            self.busy_s += time.perf_counter() - t

    def close(self) -> None:
        """Wait for every frame to be written; raises the writer's error, if any."""
        self.q.put(None)
        self.thread.join()
        if self.error is not None:
            raise self.error
        self.files.close()

    def abort(self) -> None:
        self._stop = True
        self.q.put(None)
        self.thread.join()
        self.files.discard()


def stream_frames(folder, renderer: FrameRenderer, mu_all: torch.Tensor, Lp_all: torch.Tensor,
                  opts: GenerateOptions, progress=None, cancel: threading.Event | None = None,
                  on_frames=None, provenance: dict | None = None) -> dict:
    """Render the frames of mu_all (N, K, 2), Lp_all (N, K, 3) in batches and write
    folder/frames, folder/overlay (opts.overlay) and folder/regions.json.

    The networks run in this thread and hand each batch to the writer thread (on a GPU
    one batch ahead: the next batch is queued before the previous one is copied back);
    `on_frames(start, frames (B, 3, H, W))` sees every batch as rendered.  Returns
    dict(frames, seconds, write_busy_s)."""
    from .regions import L_to_cov

    report = progress or (lambda *a: None)
    n_out = int(mu_all.shape[0])
    H, W = renderer.source.shape[-2:]
    K = int(mu_all.shape[1])
    batch = max(1, int(opts.batch_size or default_batch(renderer.device, W)))
    writer = FrameWriter(FrameFiles(folder, opts, n_out, W, H, K, provenance), max_batches=max(2, -(-8 // batch)))
    t0 = time.monotonic()

    def hand_off(start, imgs, mu_b, Lp_b):
        arr = imgs.permute(0, 2, 3, 1).contiguous().cpu().numpy()
        mu_px, cov_px = regions_to_pixels(mu_b.float(), L_to_cov(Lp_b).float(), W, H)
        writer.put(start, arr, mu_px.cpu().numpy(), cov_px.cpu().numpy())

    lookahead = renderer.device.type != "cpu"     # on the CPU rendering is synchronous anyway
    try:
        pending = None
        for start in range(0, n_out, batch):
            if cancel is not None and cancel.is_set():
                raise AngieCancelled()
            mu_b, Lp_b = mu_all[start:start + batch], Lp_all[start:start + batch]
            imgs = renderer.render(mu_b, Lp_b)
            if on_frames is not None:
                on_frames(start, imgs)
            if pending is not None:
                hand_off(*pending)
                pending = None
            if lookahead:
                pending = (start, imgs, mu_b, Lp_b)
            else:
                hand_off(start, imgs, mu_b, Lp_b)
            done = min(start + batch, n_out)
            if done < n_out:
                report("frames", done, n_out, time.monotonic() - t0)
        if pending is not None:
            hand_off(*pending)
        writer.close()
    except BaseException:
        writer.abort()
        raise
    seconds = time.monotonic() - t0
    report("frames", n_out, n_out, seconds)
    return {"frames": n_out, "seconds": seconds, "write_busy_s": writer.busy_s}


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
    mfcc, onset_codes = features_for(wave, audio_frames_needed(n_out, opts.fps), cfg)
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
    autocast_dtype(device, opts.precision)          # an unknown precision fails before any work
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

        from .provenance import record_for
        record = record_for(audio_path, image_path, model_path, opts, n_out)   # inputs are valid here
        stats = stream_frames(job.path, renderer, mu_all, Lp_all, opts, report, cancel, provenance=record)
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
                   help="frames per network batch (default: by device; never changes the frames on the CPU)")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16", "fp16"), default="auto",
                   help="auto: fp32 on the CPU, bf16 (or fp16) autocast on a GPU")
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
    p.add_argument("--no-watermark", dest="watermark", action="store_false",
                   help="leave the invisible watermark out of the frames (the provenance metadata stays)")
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
                           precision=a.precision, watermark=a.watermark)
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
