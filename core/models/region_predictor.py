"""MRAA region predictor (PCA based): image -> K regions.

Input (B, 3, H, W) in [0, 1] is downscaled by cfg.region.scale_factor with
anti-aliasing, an hourglass and a 7x7 conv give K heatmaps, softmaxed over pixels
with temperature cfg.region.temperature; each heatmap gives a mean and covariance
(`regions.heatmap_to_gaussian`), its Cholesky triple and MRAA's affine U S^(1/2).
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import ModelConfig
from .. import regions as R
from .hourglass import AntiAliasInterpolation2d, Hourglass


class RegionPredictor(nn.Module):
    def __init__(self, cfg: ModelConfig, num_channels: int = 3):
        super().__init__()
        rc = cfg.region
        self.num_regions = rc.num_regions
        self.temperature = rc.temperature
        self.down = AntiAliasInterpolation2d(num_channels, rc.scale_factor)
        self.predictor = Hourglass(rc.block_expansion, in_features=num_channels,
                                   num_blocks=rc.num_blocks, max_features=rc.max_features)
        self.regions = nn.Conv2d(self.predictor.out_filters, rc.num_regions, kernel_size=7, padding=3)

    def forward(self, image: torch.Tensor, log_heatmap: bool = False) -> dict:
        """image (B, 3, H, W) -> dict(heatmap (B, K, h, w) summing to 1 over pixels,
        mu (B, K, 2), cov (B, K, 2, 2), Lp (B, K, 3), affine (B, K, 2, 2)); with
        `log_heatmap` also its log (log_softmax: finite where the heatmap underflows,
        for the part prior's heatmap term)."""
        x = self.down(image)
        logits = self.regions(self.predictor(x)).float()     # the region maths in fp32 (bf16 training)
        b, k, h, w = logits.shape
        scaled = logits.view(b, k, h * w) / self.temperature
        heatmap = F.softmax(scaled, dim=-1).view(b, k, h, w)
        mu, cov = R.heatmap_to_gaussian(heatmap)
        out = {"heatmap": heatmap, "mu": mu, "cov": cov, "Lp": R.cov_to_L(cov),
               "affine": R.cov_to_affine(cov)}
        if log_heatmap:
            out["log_heatmap"] = F.log_softmax(scaled, dim=-1).view(b, k, h, w)
        return out
