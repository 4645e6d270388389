"""Rendering: regions + the reference image -> frames, streamed to the job's files.

`FrameRenderer` computes everything that depends only on the reference once (its
regions, the flow predictor's source inputs, the generator's encoder features) and
runs the per-frame part in inference copies of the networks (models.hourglass) in the
precision the hardware runs best (`resolve_precision`).  Determinism: the same seed and
settings (batch size, threads, precision) give the same bytes on the same machine;
another batch size may move a pixel by one 8-bit level.
`stream_frames` renders in batches and hands them to the writer threads
(writer.FrameWriter, `opts.writers`), so the networks never wait for the disk and
memory stays bounded.
"""
from __future__ import annotations

import threading
import time

import torch

from .errors import AngieCancelled, AngieInputError
from .options import GenerateOptions
from .regions import regions_to_pixels
from .writer import FrameFiles, FrameWriter, resolve_writers


PRECISIONS = ("auto", "fp32", "bf16", "fp16")
_DTYPES = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}


def cpu_has_bf16() -> bool:
    """Whether this CPU has bf16 arithmetic that oneDNN uses (AMX tiles or AVX512-BF16):
    there bf16 convolutions run several times faster than fp32 ones; elsewhere torch
    emulates bf16 (correct, but slower than fp32)."""
    cpu = getattr(torch, "cpu", None)
    checks = [getattr(cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    try:
        return (torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()
                and any(bool(c()) for c in checks if c is not None))
    except (AttributeError, RuntimeError):
        return False


def fp32_channels_last(device: torch.device) -> bool:
    """Whether the renderer's fp32 convolutions run channels-last on this device: on a GPU,
    and on a CPU whose kernels are AVX-512 ones (measured on an AMD EPYC with AVX-512,
    frame loop without writing: tiny 4.7 -> 3.9, small 23.2 -> 19.8, paper 288 -> 273
    ms/frame; an Intel Xeon with AVX-512 measured its 3x3 convolution channels-last at
    2.2x NCHW).  An AVX2-only CPU stays contiguous: there the decoder's blends with the
    warped skips and the layout copies cost what the convolutions gain (equal within 2 %);
    other CPUs were never measured and keep the plain layout."""
    if device.type == "cuda":
        return True
    try:
        return device.type == "cpu" and torch.backends.cpu.get_cpu_capability().startswith("AVX512")
    except (AttributeError, RuntimeError):
        return False


def resolve_precision(device: torch.device, precision: str | None = "auto") -> str:
    """"auto" -> the precision this device runs best: bf16 on a GPU that supports it
    (else fp16), bf16 on a CPU with bf16 hardware (`cpu_has_bf16`), else fp32.  Other
    names are checked and returned as they are."""
    precision = precision or "auto"
    if precision not in PRECISIONS:
        raise AngieInputError(f"precision '{precision}' is not one of {', '.join(PRECISIONS)}")
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    return "bf16" if device.type == "cpu" and cpu_has_bf16() else "fp32"


def precision_dtype(precision: str) -> torch.dtype | None:
    """The convolutions' dtype of a resolved precision (None: fp32)."""
    return _DTYPES[precision]


def _check_kernels(device: torch.device, dtype) -> None:
    """One small convolution in dtype: a CPU whose kernels lack it fails here, in one line."""
    try:
        with torch.inference_mode():
            torch.nn.functional.conv2d(torch.zeros(1, 4, 8, 8, device=device, dtype=dtype),
                                       torch.zeros(4, 4, 3, 3, device=device, dtype=dtype), padding=1)
    except RuntimeError:
        name = {torch.float16: "fp16", torch.bfloat16: "bf16"}[dtype]
        raise AngieInputError(f"precision '{name}' has no convolution kernels on this {device.type}; "
                              "choose auto or fp32") from None


class FrameRenderer:
    """Renders frames for driving regions against one reference image.

    Everything that depends only on the reference (its regions, the flow predictor's
    source inputs: downscaled image, affines and Gaussians; the generator's encoder
    features and skips) is computed once here, in fp32 with the modules themselves;
    `render` runs only the per-frame part, with inference copies of the flow predictor
    and the generator (models.hourglass.inference_copy: folded BatchNorm, phase up
    blocks) whose convolutions run in the resolved precision: bf16/fp16 weights
    converted once and channels-last activations (in fp32 too where `fp32_channels_last`),
    while the geometry (sparse motions, grid_sample, the mask softmax, flow, occlusion,
    the final RGB blend) stays fp32."""

    @torch.inference_mode()
    def __init__(self, model, source: torch.Tensor, precision: str = "auto"):
        from .models.hourglass import inference_copy
        self.model = model
        self.source = source
        self.device = source.device
        self.precision = resolve_precision(self.device, precision)
        self.dtype = precision_dtype(self.precision)
        if self.dtype is not None:
            _check_kernels(self.device, self.dtype)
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
        cl = fp32_channels_last(self.device)      # bf16/fp16 copies are channels-last anyway
        self.flow = inference_copy(model.flow, self.dtype, channels_last=cl)
        self.generator = inference_copy(model.generator, self.dtype, channels_last=cl)
        from .regions import L_to_cov
        self._L_to_cov = L_to_cov

    @torch.inference_mode()
    def predict_flow(self, mu: torch.Tensor, Lp: torch.Tensor) -> dict:
        """mu (B, K, 2), Lp (B, K, 3) -> the flow predictor's dict (flow, mask, occlusion), fp32."""
        return self.flow.forward_prepared(self.flow_prep, {"mu": mu, "cov": self._L_to_cov(Lp)})

    @torch.inference_mode()
    def generate(self, flow_out: dict) -> torch.Tensor:
        """The flow predictor's dict -> frames (B, 3, H, W) float32 in [0, 1]."""
        return self.generator.decode(self.encoded, flow_out["flow"], flow_out["occlusion"]).float()

    @torch.inference_mode()
    def render(self, mu: torch.Tensor, Lp: torch.Tensor) -> torch.Tensor:
        """mu (B, K, 2), Lp (B, K, 3) -> frames (B, 3, H, W) in [0, 1]."""
        return self.generate(self.predict_flow(mu, Lp))


def default_batch(device: torch.device, image_size: int | None = None) -> int:
    """Frames per network batch.  GPU: sized to its memory (about 1 GiB per 256 x 256
    frame in flight is ample in bf16; 8..64; untested: no GPU was available).  CPU
    (measured on 2 cores, CPU time per frame): at 64 x 64 a batch of 8 costs 20% less
    than frame by frame and more gains nothing; at 256 x 256 the networks are
    arithmetic-bound and batches of 1, 2 and 4 cost the same within 1.5%, so 2 keeps
    memory low."""
    if device.type == "cuda":
        total = torch.cuda.get_device_properties(device).total_memory
        per_frame = (1 << 30) * ((image_size or 256) / 256) ** 2
        return int(min(64, max(8, total // 2 // per_frame)))
    if image_size is not None and image_size > 128:
        return 2
    return 8



def stream_frames(folder, renderer: FrameRenderer, mu_all: torch.Tensor, Lp_all: torch.Tensor,
                  opts: GenerateOptions, progress=None, cancel: threading.Event | None = None,
                  on_frames=None, provenance: dict | None = None, first: int = 0,
                  region_parts=None) -> dict:
    """Render the frames of mu_all (N, K, 2), Lp_all (N, K, 3) in batches and write
    folder/frames, folder/overlay (opts.overlay) and folder/regions.json.

    The networks run in this thread and hand each batch to the writers (on a GPU
    one batch ahead: the next batch is queued before the previous one is copied back);
    `on_frames(start, frames (B, 3, H, W))` sees every batch as rendered.  `first`: the
    frames before it are on disk already (a resumed job): only their regions are
    written.  `region_parts`: the model's part of each region (checkpoint.region_parts),
    which regions.json keeps.  Returns dict(frames, seconds, write_busy_s, writers)."""
    from .regions import L_to_cov

    report = progress or (lambda *a: None)
    n_out = int(mu_all.shape[0])
    H, W = renderer.source.shape[-2:]
    K = int(mu_all.shape[1])
    batch = max(1, int(opts.batch_size or default_batch(renderer.device, W)))
    writers = resolve_writers(getattr(opts, "writers", 0), renderer.device.type)
    writer = FrameWriter(FrameFiles(folder, opts, n_out, W, H, K, provenance, region_parts),
                         max_batches=max(2, -(-8 // batch)), writers=writers)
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
    return {"frames": n_out, "seconds": seconds, "write_busy_s": writer.busy_s, "writers": writers}

