"""The options of one generation job (what the command line and the add-on set)."""
from __future__ import annotations

from dataclasses import dataclass

from .regions import ANCHOR_S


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
    precision: str = "auto"             # "auto" (render.resolve_precision: by the hardware), "fp32", "bf16", "fp16"

