"""Johnson-style generator with warped skips (MRAA's Generator without its own
flow predictor: the flow and occlusion come from `FlowPredictor`).

Details: docs/ARCHITECTURE.md, "core/models/generator.py".
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import ModelConfig
from .. import regions as R
from .hourglass import DownBlock2d, ResBlock2d, SameBlock2d, UpBlock2d, infer_conv, narrow_conv2d


class Generator(nn.Module):
    def __init__(self, cfg: ModelConfig, num_channels: int = 3):
        super().__init__()
        gc = cfg.generator
        be, mf, nd = gc.block_expansion, gc.max_features, gc.num_down_blocks
        self.skips = gc.skips
        self.first = SameBlock2d(num_channels, be, kernel_size=7)
        self.down_blocks = nn.ModuleList(
            DownBlock2d(min(mf, be * 2 ** i), min(mf, be * 2 ** (i + 1))) for i in range(nd))
        deep = min(mf, be * 2 ** nd)
        self.bottleneck = nn.Sequential(*(ResBlock2d(deep) for _ in range(gc.num_bottleneck_blocks)))
        self.up_blocks = nn.ModuleList(
            UpBlock2d(min(mf, be * 2 ** (nd - i)), min(mf, be * 2 ** (nd - i - 1))) for i in range(nd))
        self.final = nn.Conv2d(be, num_channels, kernel_size=7, padding=3)
        self.final_infer = None         # inference copies (inference_convs)

    def inference_convs(self, act) -> None:
        """For hourglass.inference_copy: the final convolution in the copy's dtype (in
        fp32 on a CPU in narrow_conv2d's column form)."""
        self.final_infer = infer_conv(self.final, act, narrow=True)

    def encode(self, source: torch.Tensor) -> list:
        """source (B, 3, H, W) -> [source, f0 (H), f1 (H/2), ..., f_n (H / 2**n)];
        element 0 is the image itself (for the final skip)."""
        out = self.first(source)
        feats = [source, out]
        for block in self.down_blocks:
            out = block(out)
            feats.append(out)
        return feats

    def decode(self, encoded: list, flow: torch.Tensor, occlusion: torch.Tensor | None) -> torch.Tensor:
        """encoded from `encode` (batch 1 or B), flow (B, h, w, 2), occlusion (B, 1, h, w)
        or None -> (B, 3, H, W) in [0, 1]."""
        flows, occs = {}, {}

        def at(size):
            if size not in flows:
                flows[size] = R.resize_flow(flow, *size)
                if occlusion is not None:
                    o = occlusion
                    if tuple(o.shape[2:]) != size:
                        o = F.interpolate(o, size=size, mode="bilinear", align_corners=R.ALIGN_CORNERS)
                    occs[size] = o
            return flows[size], occs.get(size)

        # the deepest feature is warped twice (before the bottleneck, and as the skip of
        # the first up block) with the same flow: at inference the first result is reused,
        # and a blend is one in-place lerp of the fresh decoder feature towards the warp,
        # previous + o (warped - previous): one pass instead of three, equal up to float
        # rounding (2 frames at 256 px, 64 channels: 16 -> 4 ms)
        reuse = self.skips and not torch.is_grad_enabled()
        warped_deep = []

        def apply(skip, previous):
            f, o = at(tuple(skip.shape[2:]))
            if warped_deep and skip is encoded[-1]:
                warped = warped_deep.pop()
            else:
                warped = R.warp(skip, f)
                if reuse and skip is encoded[-1] and previous is None:
                    warped_deep.append(warped)
            if o is None:
                return warped
            if previous is None:
                return warped * o
            if previous.dtype != warped.dtype:
                # an inference copy in bf16/fp16: the warp is fp32 (geometry), the blend
                # runs in the decoder's dtype and layout, which the next block takes
                warped = warped.to(previous.dtype, memory_format=torch.channels_last)
                o = o.to(previous.dtype)
            if reuse:                         # inference: the same blend, in place
                return previous.lerp_(warped, o)
            return warped * o + previous * (1.0 - o)

        out = apply(encoded[-1], None)
        out = self.bottleneck(out)
        n = len(self.up_blocks)
        for i, block in enumerate(self.up_blocks):
            if self.skips:
                out = apply(encoded[-(i + 1)], out)
            out = block(out)
        if self.skips:
            out = apply(encoded[-(n + 1)], out)
        logits = narrow_conv2d(out, self.final) if self.final_infer is None else self.final_infer(out)
        out = torch.sigmoid(logits.float())          # the RGB blend is fp32 whatever came before
        if self.skips:
            out = apply(encoded[0], out)
        return out

    def forward(self, source: torch.Tensor, flow: torch.Tensor,
                occlusion: torch.Tensor | None) -> torch.Tensor:
        return self.decode(self.encode(source), flow, occlusion)
