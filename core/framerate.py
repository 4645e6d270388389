"""The model's native frame rate and the one parser of frame-rate arguments.

Standard library only: the Blender side, tools/ and the worker all parse `--fps` here.
"""
from __future__ import annotations

import math
from fractions import Fraction

from .errors import AngieInputError

#: the video rate every network is trained at (the paper's 25 fps); motion is predicted
#: at this rate and resampled to the output rate
NATIVE_FPS = 25

FPS_MIN, FPS_MAX = 1.0, 240.0


def parse_fps(text) -> float:
    """'25', '29.97', '30000/1001' -> float in FPS_MIN..FPS_MAX, else a one-line AngieInputError."""
    try:
        v = float(Fraction(str(text).strip())) if "/" in str(text) else float(text)
    except (ValueError, ZeroDivisionError, TypeError):
        raise AngieInputError(f"--fps '{text}' is not a frame rate; give e.g. 25, 29.97 or 30000/1001") from None
    if not math.isfinite(v) or not (FPS_MIN <= v <= FPS_MAX):
        raise AngieInputError(f"--fps {text} is outside {FPS_MIN:g}..{FPS_MAX:g} frames per second")
    return v
