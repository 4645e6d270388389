"""Motion refinement (main paper section 3.4, supplement C and Table 1).

Details: docs/ARCHITECTURE.md, "core/models/refine.py".
"""
from __future__ import annotations

import torch
import torch.nn as nn

from ..config import ModelConfig, RefineConfig


def _pool_out(n: int, k: int, s: int) -> int:
    return (n - k) // s + 1


class AudioEncoder(nn.Module):
    """Table 1: MFCC window (N, 1, window, n_mfcc) -> feature (N, fc_dims[-1])."""

    def __init__(self, rcfg: RefineConfig, window: int = 28, n_mfcc: int = 12):
        super().__init__()
        c1, c2, c3, c4, c5 = rcfg.conv_channels
        self.window, self.n_mfcc = window, n_mfcc
        self.conv = nn.Sequential(
            nn.Conv2d(1, c1, 3, 1, 1), nn.ReLU(),
            nn.Conv2d(c1, c2, 3, 1, 1), nn.ReLU(),
            nn.MaxPool2d(3, (1, 2)),
            nn.Conv2d(c2, c3, 3, 1, 1), nn.ReLU(),
            nn.Conv2d(c3, c4, 3, 1, 1), nn.ReLU(),
            nn.Conv2d(c4, c5, 3, 1, 1), nn.ReLU(),
            nn.MaxPool2d(3, (2, 2)),
        )
        h = _pool_out(_pool_out(window, 3, 1), 3, 2)
        w = _pool_out(_pool_out(n_mfcc, 3, 2), 3, 2)
        if h < 1 or w < 1:
            raise ValueError(f"MFCC window {window} x {n_mfcc} is too small for the audio encoder")
        self.flat_dim = c5 * h * w          # 512 * 12 * 2 = 12288 in the paper preset
        layers, d = [], self.flat_dim
        for d_out in rcfg.fc_dims:
            layers += [nn.Linear(d, d_out), nn.ReLU()]
            d = d_out
        self.fc = nn.Sequential(*layers)
        self.out_dim = d
        # He initialisation for the ReLU stack: PyTorch's default shrinks the signal
        # layer after layer, and the 128-d feature would start near zero
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.conv(x).flatten(1))


#: weight of the velocity term of the refinement loss (see MotionRefiner.loss)
VELOCITY_WEIGHT = 1.0


class MotionRefiner(nn.Module):
    """MFCC windows (B, T, window, n_mfcc) -> residuals (B, T, K, 5) = (d mu 2, d Lp 3)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        r = cfg.refine
        self.K = cfg.num_regions
        self.window, self.n_mfcc = cfg.audio.mfcc_window, cfg.audio.n_mfcc
        self.encoder = AudioEncoder(r, self.window, self.n_mfcc)
        self.lstm = nn.LSTM(self.encoder.out_dim, r.lstm_hidden, num_layers=r.lstm_layers,
                            batch_first=True, bidirectional=True)
        self.out = nn.Linear(2 * r.lstm_hidden, self.K * 5)
        nn.init.normal_(self.out.weight, std=1e-3)
        nn.init.zeros_(self.out.bias)
        # per-cepstrum standardisation of the MFCC input, measured on the training data
        # by the trainer (set_normalisation) and saved with the weights
        self.register_buffer("mfcc_mean", torch.zeros(self.n_mfcc))
        self.register_buffer("mfcc_std", torch.ones(self.n_mfcc))
        self.register_buffer("res_scale", torch.ones(self.K * 5))

    @torch.no_grad()
    def set_normalisation(self, mean: torch.Tensor, std: torch.Tensor,
                          res_std: torch.Tensor | None = None) -> None:
        """MFCC mean and std per cepstrum (n_mfcc,); residual std per channel (K * 5,)."""
        self.mfcc_mean.copy_(torch.as_tensor(mean, dtype=self.mfcc_mean.dtype))
        self.mfcc_std.copy_(torch.as_tensor(std, dtype=self.mfcc_std.dtype).clamp_min(1e-6))
        if res_std is not None:
            self.res_scale.copy_(torch.as_tensor(res_std, dtype=self.res_scale.dtype).reshape(-1)
                                 .clamp_min(1e-6))

    def head(self, h: torch.Tensor) -> torch.Tensor:
        """BiLSTM states (B, T, 2 * lstm_hidden) -> residuals (B, T, K, 5) in grid units."""
        B, T = h.shape[:2]
        return (self.out(h) * self.res_scale).view(B, T, self.K, 5)

    def forward(self, mfcc: torch.Tensor, chunk: int | None = None) -> torch.Tensor:
        """mfcc (B, T, window, n_mfcc) -> residuals (B, T, K, 5).  chunk: run the per-frame
        audio encoder that many frames at a time, so its activations (about 100 KB per
        frame in `tiny`, 2 MB in `paper`) do not grow with T; the BiLSTM still sees the
        whole sequence.  Up to `chunk` frames this is exactly the unchunked result."""
        if mfcc.dim() != 4 or mfcc.shape[2:] != (self.window, self.n_mfcc):
            raise ValueError(f"mfcc must be (B, T, {self.window}, {self.n_mfcc}), got {tuple(mfcc.shape)}")
        h, _ = self.lstm(self.forward_features(mfcc, chunk))
        return self.head(h)

    def forward_blocked(self, rows, T: int, block: int, chunk: int | None = None) -> torch.Tensor:
        """forward() on one sequence of T frames read `block` frames at a time: rows(a, b)
        gives the MFCC windows of frames a..b-1 as (1, b - a, window, n_mfcc).  Each LSTM
        direction runs over the blocks in its own order with its state carried from block
        to block, layer after layer, so the residuals (1, T, K, 5) are the whole-sequence
        BiLSTM's (float rounding aside) for any weights; what is held is the per-frame
        features and states (D + 2 * lstm_hidden floats a frame), never a block's encoder
        activations beyond `chunk` frames."""
        block = max(1, int(block))
        spans = [(a, min(T, a + block)) for a in range(0, T, block)]
        x = torch.cat([self.forward_features(rows(a, b), chunk) for a, b in spans], dim=1)
        H, L = self.lstm.hidden_size, self.lstm.num_layers
        for layer in range(L):
            out = x.new_empty(1, T, 2 * H)
            for reverse in (False, True):
                lstm = self._direction(layer, reverse).to(x.device)
                state = None
                for a, b in (reversed(spans) if reverse else spans):
                    seg = x[:, a:b].flip(1) if reverse else x[:, a:b]
                    o, state = lstm(seg, state)
                    out[:, a:b, H * reverse:H * (reverse + 1)] = o.flip(1) if reverse else o
            x = out
        return torch.cat([self.head(x[:, a:b]) for a, b in spans], dim=1)

    def forward_features(self, mfcc: torch.Tensor, chunk: int | None = None) -> torch.Tensor:
        """The audio encoder's per-frame features (B, T, D) of MFCC windows (B, T, W, M),
        `chunk` frames at a time."""
        B, T = mfcc.shape[:2]
        W, M = self.window, self.n_mfcc
        step = T if not chunk or chunk >= T else int(chunk)
        x = (mfcc - self.mfcc_mean) / self.mfcc_std
        feats = [self.encoder(x[:, a:a + step].reshape(-1, 1, W, M)).view(B, -1, self.encoder.out_dim)
                 for a in range(0, T, step)]
        return feats[0] if len(feats) == 1 else torch.cat(feats, dim=1)

    def _direction(self, layer: int, reverse: bool) -> nn.LSTM:
        """One direction of one layer of the BiLSTM as a unidirectional nn.LSTM that
        shares its weights (forward_blocked carries each direction's state separately)."""
        sfx = f"_l{layer}" + ("_reverse" if reverse else "")
        one = nn.LSTM(self.lstm.input_size if layer == 0 else 2 * self.lstm.hidden_size,
                      self.lstm.hidden_size, batch_first=True, bias=self.lstm.bias)
        for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
            if hasattr(self.lstm, name + sfx):
                setattr(one, name + "_l0", getattr(self.lstm, name + sfx))
        return one

    def loss(self, mfcc: torch.Tensor, target_residual: torch.Tensor) -> torch.Tensor:
        """L1 between the predicted and the target residuals (B, T, K, 5), in units of
        res_scale, plus VELOCITY_WEIGHT x the L1 of their frame-to-frame differences (the
        velocity of the refined motion against the real one's)."""
        scale = self.res_scale.view(self.K, 5)
        err = (self.forward(mfcc) - target_residual) / scale
        loss = err.abs().mean()
        if VELOCITY_WEIGHT and err.shape[1] > 1:
            loss = loss + VELOCITY_WEIGHT * (err[:, 1:] - err[:, :-1]).abs().mean()
        return loss

    @staticmethod
    def split(residual: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., K, 5) -> (mu residual (..., K, 2), Lp residual (..., K, 3))."""
        return residual[..., :2], residual[..., 2:]
