"""The options of one generation job (what the command line and the add-on set)."""
from __future__ import annotations

from dataclasses import dataclass

from .errors import AngieInputError

#: the longest audio a job takes (2 hours): the frames are streamed and the rendering's
#: memory is flat in the length; the features' is not yet (README, "Long audio")
MAX_SECONDS = 2 * 3600.0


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
    writers: int = 0                    # frame-writing threads; 0: auto (writer.auto_writers, by device and cores)
    refine: bool = True                 # add the rhythmic refinement residuals
    anchor_s: float | None = None       # drift anchor (s); None: the model's (cfg.refine.anchor_s)
    fmt: str = "png"                    # "png" (sRGB 8-bit) or "exr" (half, scene-linear)
    overlay: bool = True
    overlay_width: float = 2.0
    overlay_labels: bool = False
    overlay_colors: list | None = None  # K (r, g, b, a) tuples in [0, 1]
    max_seconds: float = MAX_SECONDS
    watermark: bool = True              # invisible mark in the frames' pixels (metadata is always written)
    energy: float = 1.0                 # gesture energy: the deltas about the reference pose scaled (0..2)
    freeze: tuple = ()                  # regions held at the reference pose
    precision: str = "auto"             # "auto" (render.resolve_precision: by the hardware), "fp32", "bf16", "fp16"



def add_decoding_args(p) -> None:
    """`--sampling`, `--temperature`, `--top-k` (the GPT's code choice) of a command that
    generates motion: infer, direct, and the lab's evaluations."""
    p.add_argument("--sampling", choices=("top1", "sample"), default="top1",
                   help="top1: most probable code (the paper); sample: seeded sampling (--seed)")
    p.add_argument("--temperature", type=float, default=1.0, help="with --sampling sample")
    p.add_argument("--top-k", type=int, default=None, help="with --sampling sample")


def check_decoding(sampling: str, temperature: float, top_k: int | None) -> None:
    """Refuse a code choice the GPT cannot make, naming the flag (before any work)."""
    if sampling not in ("top1", "sample"):
        raise AngieInputError(f"--sampling '{sampling}' is not top1 or sample")
    if not temperature > 0:         # also NaN; 0 would divide the logits by zero
        raise AngieInputError(f"--temperature must be above 0 (got {temperature}); "
                              "use --sampling top1 for the most probable codes")
    if top_k is not None and top_k < 1:
        raise AngieInputError(f"--top-k must be at least 1 (got {top_k}); leave it out to sample among all codes")
