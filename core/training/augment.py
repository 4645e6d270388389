"""Colour jitter of stage-1 frame pairs: FOMM's and MRAA's `jitter_param` (brightness,
contrast, saturation and hue, each drawn in [-s, s]), the same draw for a pair's source
and driving frame, as those trainers jitter a whole video at once.  It makes the region
predictor less dependent on a look's colours; the geometry is untouched, so the part
prior's joints stay valid.  Draws come from the step's generator: a resumed run jitters
the same way."""
from __future__ import annotations

import math

import torch

# RGB <-> YIQ: a hue shift is a rotation of the (I, Q) chroma plane
_RGB2YIQ = torch.tensor([[0.299, 0.587, 0.114],
                         [0.596, -0.274, -0.322],
                         [0.211, -0.523, 0.312]])
_YIQ2RGB = torch.linalg.inv(_RGB2YIQ)


def _gray(x: torch.Tensor) -> torch.Tensor:
    return (x * _RGB2YIQ[0].to(x).view(1, 3, 1, 1)).sum(1, keepdim=True)


def jitter_colors(frames: tuple[torch.Tensor, ...], strength: float,
                  gen: torch.Generator) -> tuple[torch.Tensor, ...]:
    """frames: tensors (B, 3, H, W) in [0, 1] that belong together (source, driving);
    each sample b gets one brightness, contrast, saturation and hue draw, applied to
    every tensor.  strength 0 returns the frames as they are and draws nothing."""
    if strength <= 0:
        return frames
    b = frames[0].shape[0]
    u = (torch.rand(b, 4, generator=gen, device=gen.device) * 2 - 1) * strength
    u = u.to(frames[0].device, frames[0].dtype).view(b, 4, 1, 1)
    bright, contrast, sat, hue = 1 + u[:, 0:1], 1 + u[:, 1:2], 1 + u[:, 2:3], u[:, 3:4] * 2 * math.pi
    m, inv = _RGB2YIQ.to(frames[0]), _YIQ2RGB.to(frames[0])
    # the batches' layout is kept (stage 1 trains channels-last)
    fmt = (torch.channels_last if frames[0].is_contiguous(memory_format=torch.channels_last)
           else torch.contiguous_format)
    out = []
    for x in frames:
        x = x * bright
        mean = _gray(x).mean((2, 3), keepdim=True)
        x = (x - mean) * contrast + mean
        g = _gray(x)
        x = g + (x - g) * sat
        yiq = torch.einsum("ij,bjhw->bihw", m, x)
        c, s = torch.cos(hue), torch.sin(hue)
        i, q = yiq[:, 1:2], yiq[:, 2:3]
        yiq = torch.cat([yiq[:, :1], c * i - s * q, s * i + c * q], 1)
        out.append(torch.einsum("ij,bjhw->bihw", inv, yiq).clamp(0, 1).contiguous(memory_format=fmt))
    return tuple(out)
