"""Rendering: regions + the reference image -> frames, streamed to the job's files.

`FrameRenderer` computes everything that depends only on the reference once (its
regions, the flow predictor's source inputs, the generator's encoder features) and
runs the per-frame part in the blocks' inference forms (models.hourglass).
`stream_frames` renders in batches and hands them to the one writer thread
(writer.FrameWriter), so the networks never wait for the disk and memory stays bounded.
"""
from __future__ import annotations

import contextlib
import threading
import time
import weakref

import torch

from .errors import AngieCancelled, AngieInputError
from .options import GenerateOptions
from .regions import regions_to_pixels
from .writer import FrameFiles, FrameWriter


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



def stream_frames(folder, renderer: FrameRenderer, mu_all: torch.Tensor, Lp_all: torch.Tensor,
                  opts: GenerateOptions, progress=None, cancel: threading.Event | None = None,
                  on_frames=None, provenance: dict | None = None, first: int = 0) -> dict:
    """Render the frames of mu_all (N, K, 2), Lp_all (N, K, 3) in batches and write
    folder/frames, folder/overlay (opts.overlay) and folder/regions.json.

    The networks run in this thread and hand each batch to the writer thread (on a GPU
    one batch ahead: the next batch is queued before the previous one is copied back);
    `on_frames(start, frames (B, 3, H, W))` sees every batch as rendered.  `first`: the
    frames before it are on disk already (a resumed job): only their regions are
    written.  Returns dict(frames, seconds, write_busy_s)."""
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
        for start in range(0, first, 1024):
            mu_px, cov_px = regions_to_pixels(mu_all[start:first][:1024].float(),
                                              L_to_cov(Lp_all[start:first][:1024]).float(), W, H)
            writer.put(start, None, mu_px.cpu().numpy(), cov_px.cpu().numpy())
        pending = None
        for start in range(first, n_out, batch):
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

