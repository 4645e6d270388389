"""VQ-Motion Extractor (main paper section 3.2, supplement C).

Details: docs/ARCHITECTURE.md, "core/models/vq.py".
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import ModelConfig


class Quantizer(nn.Module):
    """M codebook entries of dimension l; nearest-neighbour lookup, straight-through."""

    def __init__(self, M: int, l: int, usage_decay: float = 0.99):
        super().__init__()
        self.M, self.l = M, l
        self.usage_decay = usage_decay
        self.codebook = nn.Parameter(torch.empty(M, l).uniform_(-1.0 / M, 1.0 / M))
        self.register_buffer("usage", torch.zeros(M))   # EMA of assignments per batch
        self.register_buffer("hits", torch.zeros(M))    # assignments since the last reset

    @staticmethod
    def flatten(z_e: torch.Tensor) -> torch.Tensor:
        """(B, l, T') -> (B * T', l)."""
        return z_e.transpose(1, 2).reshape(-1, z_e.shape[1])

    def lookup(self, z_e: torch.Tensor) -> torch.Tensor:
        """Encoder outputs (B, l, T') -> codes (B, T') long, the nearest entries."""
        B, l, T = z_e.shape
        flat = self.flatten(z_e)
        cb = self.codebook
        d = (flat.pow(2).sum(1, keepdim=True) - 2.0 * flat @ cb.t() + cb.pow(2).sum(1)[None, :])
        return d.argmin(dim=1).view(B, T)

    def embed(self, codes: torch.Tensor) -> torch.Tensor:
        """Codes (B, T') -> entries (B, l, T')."""
        return F.embedding(codes, self.codebook).transpose(1, 2)

    def forward(self, z_e: torch.Tensor):
        """-> codes (B, T'), z_q (B, l, T') with straight-through gradient to z_e,
        codebook loss MSE(z_q, sg[z_e]), commitment loss MSE(z_e, sg[z_q])."""
        codes = self.lookup(z_e)
        z_q = self.embed(codes)
        codebook_loss = F.mse_loss(z_q, z_e.detach())
        commit_loss = F.mse_loss(z_e, z_q.detach())
        z_q_st = z_e + (z_q - z_e).detach()
        if self.training:
            with torch.no_grad():
                counts = torch.bincount(codes.reshape(-1), minlength=self.M).to(self.hits.dtype)
                self.hits.add_(counts)
                self.usage.mul_(self.usage_decay).add_(counts, alpha=1.0 - self.usage_decay)
        return codes, z_q_st, codebook_loss, commit_loss

    @staticmethod
    def perplexity(codes: torch.Tensor, M: int) -> torch.Tensor:
        """exp(entropy) of the code histogram: 1 when one entry is used, M when all equally."""
        p = torch.bincount(codes.reshape(-1), minlength=M).float()
        p = p / p.sum().clamp_min(1.0)
        return torch.exp(-(p * torch.log(p.clamp_min(1e-10))).sum())

    @torch.no_grad()
    def reset_dead_codes(self, z_e_flat: torch.Tensor, threshold: float = 1.0,
                         generator: torch.Generator | None = None) -> int:
        """Re-initialise the entries assigned fewer than `threshold` times since the last
        call to random rows of `z_e_flat` (N, l), encoder outputs of the current batch.
        Live entries are untouched.  Starts a new counting window; returns how many
        entries were reset."""
        N = z_e_flat.shape[0]
        if N == 0:
            return 0
        dead = self.hits < threshold
        n_dead = int(dead.sum())
        if n_dead:
            z = z_e_flat.detach().to(self.codebook.dtype)
            gdev = generator.device if generator is not None else "cpu"
            if N >= n_dead:
                idx = torch.randperm(N, generator=generator, device=gdev)[:n_dead]
            else:
                idx = torch.randint(0, N, (n_dead,), generator=generator, device=gdev)
            self.codebook.data[dead] = z[idx.to(z.device)]
            self.usage[dead] = 0.0
        self.hits.zero_()
        return n_dead


def _encoder(c_in: int, hidden: int, code_dim: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv1d(c_in, hidden, 3, stride=2, padding=1), nn.ReLU(),
        nn.Conv1d(hidden, hidden, 3, stride=2, padding=1), nn.ReLU(),
        nn.Conv1d(hidden, code_dim, 3, stride=2, padding=1),
    )


def _decoder(code_dim: int, hidden: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv1d(code_dim, hidden, 3, 1, 1), nn.ReLU(),
        nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv1d(hidden, hidden, 3, 1, 1), nn.ReLU(),
        nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv1d(hidden, c_out, 3, 1, 1),
    )


class VQMotion(nn.Module):
    """The two-stream VQ-VAE over (d_mu (B, 2K, T), d_L (B, 3K, T)); T a multiple of 8."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        v = cfg.vq
        if v.downsample != 8:
            raise ValueError(f"VQMotion has three stride-2 convolutions (downsampling 8), "
                             f"config asks for {v.downsample}")
        self.cfg = cfg
        self.K = cfg.num_regions
        self.M = v.codebook_size
        self.beta = v.beta
        self.downsample = 8
        self.channels = {"mu": 2 * self.K, "L": 3 * self.K}
        self.enc_mu = _encoder(2 * self.K, v.hidden, v.code_dim)
        self.enc_L = _encoder(3 * self.K, v.hidden, v.code_dim)
        self.quant_mu = Quantizer(v.codebook_size, v.code_dim)
        self.quant_L = Quantizer(v.codebook_size, v.code_dim)
        self.dec_mu = _decoder(v.code_dim, v.hidden, 2 * self.K)
        self.dec_L = _decoder(v.code_dim, v.hidden, 3 * self.K)
        # per-channel standard deviation of the deltas (see the module docstring)
        self.register_buffer("scale_mu", torch.ones(2 * self.K))
        self.register_buffer("scale_L", torch.ones(3 * self.K))

    #: smallest per-channel scale: a channel that never moves is not blown up
    SCALE_FLOOR = 1e-6

    @torch.no_grad()
    def set_normalisation(self, std_mu: torch.Tensor, std_L: torch.Tensor) -> None:
        """Per-channel standard deviations (2K,), (3K,) of the training deltas."""
        self.scale_mu.copy_(torch.as_tensor(std_mu, dtype=self.scale_mu.dtype).clamp_min(self.SCALE_FLOOR))
        self.scale_L.copy_(torch.as_tensor(std_L, dtype=self.scale_L.dtype).clamp_min(self.SCALE_FLOOR))

    def normalise(self, d_mu: torch.Tensor, d_L: torch.Tensor):
        """Deltas (B, C, T) in grid units -> the normalised units the networks read."""
        return d_mu / self.scale_mu[:, None], d_L / self.scale_L[:, None]

    def _check(self, d_mu: torch.Tensor, d_L: torch.Tensor) -> None:
        if d_mu.dim() != 3 or d_mu.shape[1] != 2 * self.K:
            raise ValueError(f"d_mu must be (B, {2 * self.K}, T), got {tuple(d_mu.shape)}")
        if d_L.dim() != 3 or d_L.shape[1] != 3 * self.K:
            raise ValueError(f"d_L must be (B, {3 * self.K}, T), got {tuple(d_L.shape)}")
        if d_mu.shape[2] != d_L.shape[2] or d_mu.shape[2] % self.downsample:
            raise ValueError(f"d_mu and d_L need the same T, a multiple of {self.downsample}; "
                             f"got {d_mu.shape[2]} and {d_L.shape[2]}")

    # --- the three stages ---------------------------------------------------------------
    def encode(self, d_mu: torch.Tensor, d_L: torch.Tensor):
        """Deltas in grid units -> (z_e_mu, z_e_L), each (B, l, T / 8)."""
        n_mu, n_L = self.normalise(d_mu, d_L)
        return self.enc_mu(n_mu), self.enc_L(n_L)

    def quantize(self, z_e_mu: torch.Tensor, z_e_L: torch.Tensor):
        """-> (codes_mu, codes_L, z_q_mu, z_q_L): codes (B, T') long, z_q (B, l, T') with
        the straight-through gradient (forward value = codebook entries)."""
        codes_mu, z_q_mu, _, _ = self.quant_mu(z_e_mu)
        codes_L, z_q_L, _, _ = self.quant_L(z_e_L)
        return codes_mu, codes_L, z_q_mu, z_q_L

    def decode(self, z_q_mu: torch.Tensor, z_q_L: torch.Tensor):
        """(B, l, T') each -> (d_mu (B, 2K, 8T'), d_L (B, 3K, 8T')) in grid units."""
        return (self.dec_mu(z_q_mu) * self.scale_mu[:, None],
                self.dec_L(z_q_L) * self.scale_L[:, None])

    def decode_codes(self, codes_mu: torch.Tensor, codes_L: torch.Tensor):
        """Codes (B, T') each -> (d_mu (B, 2K, 8T'), d_L (B, 3K, 8T'))."""
        return self.decode(self.quant_mu.embed(codes_mu), self.quant_L.embed(codes_L))

    @torch.no_grad()
    def encode_codes(self, d_mu: torch.Tensor, d_L: torch.Tensor):
        """Motion -> (codes_mu, codes_L) (B, T'), without touching the usage counters:
        the GPT's training targets."""
        self._check(d_mu, d_L)
        z_mu, z_L = self.encode(d_mu, d_L)
        return self.quant_mu.lookup(z_mu), self.quant_L.lookup(z_L)

    # --- training -------------------------------------------------------------------------
    def forward(self, d_mu: torch.Tensor, d_L: torch.Tensor) -> dict:
        """-> dict(recon_mu, recon_L, codes_mu, codes_L, loss, parts); `parts` holds the
        detached terms (recon/codebook/commit per stream) and the code perplexities."""
        self._check(d_mu, d_L)
        z_e_mu, z_e_L = self.encode(d_mu, d_L)
        codes_mu, z_q_mu, cb_mu, cm_mu = self.quant_mu(z_e_mu)
        codes_L, z_q_L, cb_L, cm_L = self.quant_L(z_e_L)
        recon_mu, recon_L = self.decode(z_q_mu, z_q_L)
        n_mu, n_L = self.normalise(d_mu, d_L)
        r_mu, r_L = self.normalise(recon_mu, recon_L)
        rec_mu = F.l1_loss(r_mu, n_mu)        # in the normalised units
        rec_L = F.l1_loss(r_L, n_L)
        loss = (rec_mu + cb_mu + self.beta * cm_mu) + (rec_L + cb_L + self.beta * cm_L)
        parts = {
            "recon_mu": rec_mu.detach(), "codebook_mu": cb_mu.detach(), "commit_mu": cm_mu.detach(),
            "recon_L": rec_L.detach(), "codebook_L": cb_L.detach(), "commit_L": cm_L.detach(),
            "perplexity_mu": Quantizer.perplexity(codes_mu, self.M),
            "perplexity_L": Quantizer.perplexity(codes_L, self.M),
        }
        return {"recon_mu": recon_mu, "recon_L": recon_L, "norm_recon_mu": r_mu,
                "norm_recon_L": r_L, "norm_mu": n_mu, "norm_L": n_L, "codes_mu": codes_mu,
                "codes_L": codes_L, "loss": loss, "parts": parts}

    def loss(self, d_mu: torch.Tensor, d_L: torch.Tensor) -> torch.Tensor:
        return self.forward(d_mu, d_L)["loss"]

    @torch.no_grad()
    def reset_dead_codes(self, d_mu: torch.Tensor, d_L: torch.Tensor, threshold: float = 1.0,
                         generator: torch.Generator | None = None) -> tuple[int, int]:
        """Dead-code reset of both codebooks from the encoder outputs of this batch (see
        the module docstring); returns the number of entries reset per stream."""
        self._check(d_mu, d_L)
        z_mu, z_L = self.encode(d_mu, d_L)
        n_mu = self.quant_mu.reset_dead_codes(Quantizer.flatten(z_mu), threshold, generator)
        n_L = self.quant_L.reset_dead_codes(Quantizer.flatten(z_L), threshold, generator)
        return n_mu, n_L
