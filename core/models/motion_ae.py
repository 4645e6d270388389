"""The motion autoencoder whose latent space FGD and Diversity are measured in.

Details: docs/ARCHITECTURE.md, "core/models/motion_ae.py".
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import ModelConfig

#: (hidden channels, latent dimension) by config preset name
AE_SIZES = {"paper": (256, 128), "tiny": (64, 32)}
#: temporal downsampling of the encoder (two stride-2 convolutions)
AE_DOWNSAMPLE = 4
#: tensor-name prefix of the autoencoder inside a model file (stage "fgd")
PREFIX = "fgd_ae."
#: smallest per-channel scale (grid units): channels that never move are not blown up
SCALE_FLOOR = 1e-4


def ae_sizes(cfg: ModelConfig) -> tuple[int, int]:
    """(hidden, latent) for a config: by preset name, else by K (>= 16 -> paper)."""
    if cfg.name in AE_SIZES:
        return AE_SIZES[cfg.name]
    return AE_SIZES["paper"] if cfg.num_regions >= 16 else AE_SIZES["tiny"]


class MotionAutoencoder(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.clip_frames % AE_DOWNSAMPLE:
            raise ValueError(f"clip_frames {cfg.clip_frames} must be a multiple of {AE_DOWNSAMPLE}")
        self.cfg = cfg
        self.K = cfg.num_regions
        self.T = cfg.clip_frames
        h, d = ae_sizes(cfg)
        self.hidden, self.latent_dim = h, d
        c = 5 * self.K
        self.channels = c
        # per-channel scale of the relative motion (set by metrics.train_motion_ae)
        self.register_buffer("scale", torch.ones(c))
        act = lambda: nn.LeakyReLU(0.2)
        self.enc = nn.Sequential(
            nn.Conv1d(c, h, 3, 1, 1), act(),
            nn.Conv1d(h, h, 4, 2, 1), act(),
            nn.Conv1d(h, 2 * h, 4, 2, 1), act(),
            nn.Conv1d(2 * h, 2 * h, 3, 1, 1), act(),
        )
        self.to_latent = nn.Linear(2 * h, d)
        self.from_latent = nn.Linear(d, 2 * h * (self.T // AE_DOWNSAMPLE))
        self.dec = nn.Sequential(
            act(),
            nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv1d(2 * h, h, 3, 1, 1), act(),
            nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv1d(h, h, 3, 1, 1), act(),
            nn.Conv1d(h, c, 3, 1, 1),
        )

    # --- input --------------------------------------------------------------------------
    def prepare(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, K, 5) motion -> (B, 5K, T) relative to frame 0, divided by `scale`."""
        if x.dim() != 4 or x.shape[2:] != (self.K, 5):
            raise ValueError(f"motion must be (B, T, {self.K}, 5), got {tuple(x.shape)}")
        x = x.to(self.scale.dtype)
        rel = (x - x[:, :1]).flatten(2) / self.scale
        return rel.transpose(1, 2).contiguous()

    # --- networks -----------------------------------------------------------------------
    def encode(self, prepared: torch.Tensor) -> torch.Tensor:
        """(B, 5K, T) -> latent (B, D)."""
        return self.to_latent(self.enc(prepared).mean(dim=2))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """latent (B, D) -> (B, 5K, cfg.clip_frames) (relative, scaled)."""
        h = self.from_latent(z).view(z.shape[0], 2 * self.hidden, self.T // AE_DOWNSAMPLE)
        return self.dec(h)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (reconstruction (B, 5K, T), target (B, 5K, T)), both relative and scaled."""
        target = self.prepare(x)
        return self.decode(self.encode(target)), target

    def loss(self, x: torch.Tensor) -> torch.Tensor:
        """Reconstruction L1 of clips (B, cfg.clip_frames, K, 5)."""
        recon, target = self.forward(x)
        return F.l1_loss(recon, target)

    @torch.no_grad()
    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, K, 5) -> (B, D): the latent FGD and Diversity are measured in."""
        return self.encode(self.prepare(x))

    # --- model files --------------------------------------------------------------------
    def state_for_file(self) -> dict[str, torch.Tensor]:
        """Tensors under `PREFIX`, ready to be merged into a model file (stage "fgd")."""
        return {PREFIX + k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}

    def load_prefixed(self, tensors: dict[str, torch.Tensor]) -> None:
        """Restore from a dict of prefixed tensors (other keys are ignored)."""
        own = {k[len(PREFIX):]: v for k, v in tensors.items() if k.startswith(PREFIX)}
        self.load_state_dict(own, strict=True)


def load_from_file(path, cfg: ModelConfig) -> MotionAutoencoder | None:
    """The autoencoder stored in a model file under `PREFIX`, or None when there is none
    (or its shapes do not fit `cfg`)."""
    from safetensors import safe_open
    with safe_open(str(path), framework="pt") as f:
        keys = [k for k in f.keys() if k.startswith(PREFIX)]
        if not keys:
            return None
        tensors = {k: f.get_tensor(k) for k in keys}
    ae = MotionAutoencoder(cfg)
    want = {PREFIX + k: tuple(v.shape) for k, v in ae.state_dict().items()}
    if set(want) != set(tensors) or any(tuple(tensors[k].shape) != s for k, s in want.items()):
        return None
    ae.load_prefixed(tensors)
    return ae.eval()
