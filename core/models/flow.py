"""MRAA pixel-wise flow predictor without background motion (ANGIE drops it:
the background motion is the identity).

Details: docs/ARCHITECTURE.md, "core/models/flow.py".
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import ModelConfig
from .. import regions as R
from .hourglass import AntiAliasInterpolation2d, Hourglass, InferConv


def _expand(t: torch.Tensor, b: int) -> torch.Tensor:
    if t.shape[0] == b:
        return t
    if t.shape[0] != 1:
        raise ValueError(f"prepared source batch {t.shape[0]} vs driving batch {b}")
    return t.expand(b, *t.shape[1:])


class FlowPredictor(nn.Module):
    def __init__(self, cfg: ModelConfig, num_channels: int = 3):
        super().__init__()
        fc = cfg.flow
        self.num_regions = cfg.num_regions
        self.num_channels = num_channels
        self.down = AntiAliasInterpolation2d(num_channels, fc.scale_factor)
        self.hourglass = Hourglass(fc.block_expansion,
                                   in_features=(self.num_regions + 1) * (num_channels + 1),
                                   num_blocks=fc.num_blocks, max_features=fc.max_features)
        self.mask = nn.Conv2d(self.hourglass.out_filters, self.num_regions + 1, kernel_size=7, padding=3)
        self.occlusion = nn.Conv2d(self.hourglass.out_filters, 1, kernel_size=7, padding=3)
        self.heads = None               # inference copies: both heads in one (inference_convs)

    def inference_convs(self, act) -> None:
        """For hourglass.inference_copy: the mask and occlusion heads read the same
        features with the same 7 x 7 window, so one convolution to K + 2 channels (a
        convolution to 1 channel runs at a tenth of the usual rate on a CPU)."""
        self.heads = InferConv(torch.cat([self.mask.weight, self.occlusion.weight]),
                               torch.cat([self.mask.bias, self.occlusion.bias]), self.mask.padding, act)

    def prepare_source(self, source_image: torch.Tensor, source_regions: dict) -> dict:
        """Everything that depends only on the source: dict(image (B, 3, h, w), mu,
        affine (B, K, 2, 2), gaussian (B, K, h, w))."""
        img = self.down(source_image)
        h, w = img.shape[2:]
        mu, cov = source_regions["mu"], source_regions["cov"]
        return {"image": img, "mu": mu, "affine": R.cov_to_affine(cov),
                "gaussian": R.gaussian_heatmap(mu, cov, h, w)}

    def sparse_motions(self, prep: dict, driving_regions: dict) -> torch.Tensor:
        """(B, K + 1, h, w, 2): index 0 the identity (background), 1.. the regions."""
        mu_d, cov_d = driving_regions["mu"], driving_regions["cov"]
        b = mu_d.shape[0]
        h, w = prep["image"].shape[2:]
        grid = R.make_grid(h, w, mu_d.device, mu_d.dtype)
        a = torch.matmul(_expand(prep["affine"], b), R.inv2x2(R.cov_to_affine(cov_d)))
        a = a * torch.where(a[..., :1, :1] >= 0, 1.0, -1.0).to(a.dtype)
        t = _expand(prep["mu"], b) - torch.einsum("bkij,bkj->bki", a, mu_d)
        motions = torch.einsum("bkij,hwj->bkhwi", a, grid) + t[:, :, None, None, :]
        bg = grid.expand(b, 1, h, w, 2)
        return torch.cat([bg, motions], dim=1)

    def forward_prepared(self, prep: dict, driving_regions: dict) -> dict:
        """-> dict(flow (B, h, w, 2), mask (B, K + 1, h, w), occlusion (B, 1, h, w))."""
        return self.forward_motions(prep, driving_regions, self.sparse_motions(prep, driving_regions))

    def forward_motions(self, prep: dict, driving_regions: dict, motions: torch.Tensor) -> dict:
        """`forward_prepared` with the sparse motions (B, K + 1, h, w, 2) given (the
        renderer computes them frame by frame: their small per-region tensors go through
        vectorised transcendental functions whose last bits depend on the batch)."""
        mu_d, cov_d = driving_regions["mu"], driving_regions["cov"]
        b, k = mu_d.shape[:2]
        src = _expand(prep["image"], b)
        c, h, w = src.shape[1:]
        heat = R.gaussian_heatmap(mu_d, cov_d, h, w) - _expand(prep["gaussian"], b)
        heat = torch.cat([torch.zeros_like(heat[:, :1]), heat], dim=1)            # (B, K+1, h, w)
        rep = src.unsqueeze(1).expand(b, k + 1, c, h, w).reshape(b * (k + 1), c, h, w)
        deformed = F.grid_sample(rep, motions.reshape(b * (k + 1), h, w, 2), mode="bilinear",
                                 padding_mode="zeros", align_corners=R.ALIGN_CORNERS)
        deformed = deformed.view(b, k + 1, c, h, w)
        x = torch.cat([heat.unsqueeze(2), deformed], dim=2).view(b, (k + 1) * (c + 1), h, w)
        feat = self.hourglass(x)
        if self.heads is not None:         # an inference copy: feat comes as parts
            heads = self.heads(feat)
            mask_logits, occ_logits = heads[:, :k + 1], heads[:, k + 1:]
        else:
            mask_logits, occ_logits = self.mask(feat), self.occlusion(feat)
        # the mask, flow and occlusion are geometry: fp32 whatever the convolutions ran in
        mask_logits, occ_logits = mask_logits.float(), occ_logits.float()
        mask = F.softmax(mask_logits, dim=1)
        flow = torch.einsum("bkhw,bkhwi->bhwi", mask, motions)
        occlusion = torch.sigmoid(occ_logits)
        return {"flow": flow, "mask": mask, "mask_logits": mask_logits, "occlusion": occlusion,
                "occlusion_logits": occ_logits}

    def forward(self, source_image: torch.Tensor, driving_regions: dict, source_regions: dict) -> dict:
        return self.forward_prepared(self.prepare_source(source_image, source_regions), driving_regions)
