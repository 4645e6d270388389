"""The motion representation (MRAA regions, ANGIE's Cholesky form), batched torch.

Details: docs/ARCHITECTURE.md, "core/regions.py".
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

#: the paper's positivity constraint: l1, l3 = ReLU(.) + L_EPS
L_EPS = 1e-5
#: variance floor used by the closed forms (L_EPS ** 2), keeps sqrt and its gradient finite
VAR_FLOOR = L_EPS ** 2
#: grid_sample / interpolate convention matching `make_grid` (pixel centres)
ALIGN_CORNERS = False


# --------------------------------------------------------------------------- grid

def make_grid(h: int, w: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """(h, w, 2) grid of pixel-centre coordinates; [..., 0] = x (column), [..., 1] = y (row)."""
    x = (2.0 * torch.arange(w, device=device, dtype=dtype) + 1.0) / w - 1.0
    y = (2.0 * torch.arange(h, device=device, dtype=dtype) + 1.0) / h - 1.0
    return torch.stack([x.view(1, w).expand(h, w), y.view(h, 1).expand(h, w)], dim=-1)


# --------------------------------------------------------------------- heatmaps

def heatmap_to_gaussian(heatmap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and covariance of (already softmaxed) heatmaps (..., H, W).

    mu = sum_z H(z) z (..., 2); C = sum_z H(z) (z - mu)(z - mu)^T (..., 2, 2), in the
    centred form (no E[zz^T] - mu mu^T cancellation); C is exactly symmetric.
    """
    h, w = heatmap.shape[-2:]
    g = make_grid(h, w, heatmap.device, heatmap.dtype)
    gx, gy = g[..., 0], g[..., 1]
    mx = (heatmap * gx).sum(dim=(-2, -1))
    my = (heatmap * gy).sum(dim=(-2, -1))
    dx = gx - mx[..., None, None]
    dy = gy - my[..., None, None]
    cxx = (heatmap * dx * dx).sum(dim=(-2, -1))
    cxy = (heatmap * dx * dy).sum(dim=(-2, -1))
    cyy = (heatmap * dy * dy).sum(dim=(-2, -1))
    mu = torch.stack([mx, my], dim=-1)
    cov = torch.stack([torch.stack([cxx, cxy], -1), torch.stack([cxy, cyy], -1)], -2)
    return mu, cov


def gaussian_heatmap(mu: torch.Tensor, cov: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """exp(-0.5 (z - mu)^T C^-1 (z - mu)) on the (h, w) grid: mu (..., 2), cov (..., 2, 2)
    -> (..., h, w).  Unnormalised (peak 1), as MRAA's region2gaussian.  The 2 x 2
    inverse is closed form; det is floored and the quadratic form clamped at 0 so
    near-singular covariances give thin Gaussians, never NaN or inf."""
    g = make_grid(h, w, mu.device, mu.dtype)
    dx = g[..., 0] - mu[..., 0, None, None]
    dy = g[..., 1] - mu[..., 1, None, None]
    a = cov[..., 0, 0, None, None]
    b = 0.5 * (cov[..., 0, 1] + cov[..., 1, 0])[..., None, None]
    c = cov[..., 1, 1, None, None]
    det = (a * c - b * b).clamp_min(VAR_FLOOR ** 2)
    q = (c * dx * dx - 2.0 * b * dx * dy + a * dy * dy).clamp_min(0.0) / det
    return torch.exp(-0.5 * q)


# ------------------------------------------------------------------ Cholesky form

def positive_L(raw: torch.Tensor) -> torch.Tensor:
    """The paper's constraint on a predicted factor (..., 3): l1, l3 -> ReLU(.) + 1e-5,
    l2 unchanged.  Any raw triple becomes a valid Cholesky factor (diagonal >= 1e-5)."""
    return torch.stack([F.relu(raw[..., 0]) + L_EPS, raw[..., 1], F.relu(raw[..., 2]) + L_EPS], -1)


def L_matrix(Lp: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 2, 2) lower-triangular [[l1, 0], [l2, l3]] (no constraint applied)."""
    z = torch.zeros_like(Lp[..., 0])
    return torch.stack([torch.stack([Lp[..., 0], z], -1),
                        torch.stack([Lp[..., 1], Lp[..., 2]], -1)], -2)


def cov_to_L(cov: torch.Tensor) -> torch.Tensor:
    """Closed-form Cholesky factor of 2 x 2 SPD matrices: (..., 2, 2) -> Lp (..., 3).

    l1 = sqrt(c00), l2 = c10 / l1, l3 = sqrt(c11 - l2^2), with c10 the symmetrised
    off-diagonal and both radicands floored at VAR_FLOOR (so l1, l3 >= 1e-5, the same
    floor as `positive_L`) which keeps values and gradients finite for near-singular C.
    """
    c00 = cov[..., 0, 0]
    c10 = 0.5 * (cov[..., 1, 0] + cov[..., 0, 1])
    c11 = cov[..., 1, 1]
    l1 = torch.sqrt(c00.clamp_min(VAR_FLOOR))
    l2 = c10 / l1
    l3 = torch.sqrt((c11 - l2 * l2).clamp_min(VAR_FLOOR))
    return torch.stack([l1, l2, l3], -1)


def L_to_cov(Lp: torch.Tensor, constrain: bool = True) -> torch.Tensor:
    """Lp (..., 3) -> C = L L^T (..., 2, 2), exactly symmetric.

    With `constrain` (the default, for anything predicted) `positive_L` is applied
    first, so every input gives an SPD matrix; note this adds 1e-5 to an already
    valid diagonal.  `constrain=False` is the exact inverse of `cov_to_L`."""
    if constrain:
        Lp = positive_L(Lp)
    l1, l2, l3 = Lp[..., 0], Lp[..., 1], Lp[..., 2]
    c00 = l1 * l1
    c01 = l1 * l2
    c11 = l2 * l2 + l3 * l3
    return torch.stack([torch.stack([c00, c01], -1), torch.stack([c01, c11], -1)], -2)


# ---------------------------------------------------------------------- affine

def cov_to_affine(cov: torch.Tensor) -> torch.Tensor:
    """MRAA's region affine A = U S^(1/2) where C = U S U^T (the SVD of SPD C), (..., 2, 2).

    Closed-form 2 x 2 eigendecomposition, batched, no CPU round trip.  Convention:
    singular values in descending order (first column of U = major axis, as SVD);
    U is a proper rotation [[cos t, -sin t], [sin t, cos t]] (det U = +1) with
    t = atan2(2 c01, c00 - c11) / 2 in (-pi/2, pi/2], i.e. U[..., 0, 0] >= 0: the
    major axis points to +x.  A is then a continuous function of C except where no
    continuous choice exists: the major axis exactly vertical (t = +-pi/2, U -> -U)
    and isotropic C (r <= 1e-6 * trace/2, where t is undefined and 0 is used).  The
    flow predictor's sign fix (A_src A_drv^-1 times sign of its [0, 0]) removes the
    remaining +-U ambiguity.  Eigenvalues are floored at VAR_FLOOR; values and
    gradients stay finite for singular and isotropic C.
    """
    a = cov[..., 0, 0]
    c = cov[..., 1, 1]
    b = 0.5 * (cov[..., 0, 1] + cov[..., 1, 0])
    m = 0.5 * (a + c)
    hd = 0.5 * (a - c)
    r2 = hd * hd + b * b
    iso = r2 <= (1e-6 * m.abs()) ** 2 + torch.finfo(cov.dtype).tiny
    r = torch.where(iso, torch.zeros_like(r2), torch.sqrt(torch.where(iso, torch.ones_like(r2), r2)))
    lam1 = (m + r).clamp_min(VAR_FLOOR)
    det = (a * c - b * b).clamp_min(0.0)
    lam2 = (det / lam1).clamp_min(VAR_FLOOR)           # accurate small eigenvalue (no m - r)
    t = 0.5 * torch.atan2(torch.where(iso, torch.zeros_like(b), b),
                          torch.where(iso, torch.ones_like(hd), hd))
    cos = torch.cos(t).clamp_min(0.0)                  # cos(pi/2) rounds to -4e-8 in float32
    sin = torch.sin(t)
    s1 = torch.sqrt(lam1)
    s2 = torch.sqrt(lam2)
    return torch.stack([torch.stack([cos * s1, -sin * s2], -1),
                        torch.stack([sin * s1, cos * s2], -1)], -2)


def inv2x2(m: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse of (..., 2, 2) matrices (|det| floored at 1e-20)."""
    a, b, c, d = m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1]
    det = a * d - b * c
    det = torch.where(det >= 0, det.clamp_min(1e-20), det.clamp_max(-1e-20))
    return torch.stack([torch.stack([d, -b], -1), torch.stack([-c, a], -1)], -2) / det[..., None, None]


# ---------------------------------------------------------------------- deltas

def to_deltas(mu: torch.Tensor, Lp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Position-irrelevant form of sequences (B, T, ...): d[:, 0] = 0,
    d[:, j] = x[:, j] - x[:, j-1].  Returns (d_mu, d_L)."""
    def d(x):
        return torch.cat([torch.zeros_like(x[:, :1]), x[:, 1:] - x[:, :-1]], dim=1)
    return d(mu), d(Lp)


def anchor_decay(anchor_s: float, fps: float) -> float:
    """The per-frame `decay` of `from_deltas` for a drift anchor of time constant
    anchor_s seconds at fps frames per second; 1 (the paper's plain sum) for anchor_s <= 0."""
    return math.exp(-1.0 / (anchor_s * fps)) if anchor_s > 0 else 1.0


def from_deltas(d_mu: torch.Tensor, d_L: torch.Tensor, mu0: torch.Tensor,
                Lp0: torch.Tensor, decay: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of `to_deltas`: x[:, 0] = x0 exactly, x[:, j] = x0 + sum_{1<=i<=j} d[:, i].
    d[:, 0] is ignored (it is 0 by construction).  mu0 (B, K, 2), Lp0 (B, K, 3).
    The L returned is not constrained: `L_to_cov` applies `positive_L`.

    decay < 1 is the drift anchor of long generations (not in the paper): the offset
    from x0 follows y_j = decay * y_{j-1} + d_j, so errors of decoded deltas fade with a
    time constant of -1 / ln(decay) frames instead of accumulating.  decay = 1 is the
    paper's cumulative sum."""
    def integrate(d, x0):
        steps = torch.cat([torch.zeros_like(d[:, :1]), d[:, 1:]], dim=1)
        if decay >= 1.0:
            return x0.unsqueeze(1) + torch.cumsum(steps, dim=1)
        y = torch.zeros_like(steps[:, 0])
        out = []
        for j in range(steps.shape[1]):
            y = decay * y + steps[:, j]
            out.append(y)
        return x0.unsqueeze(1) + torch.stack(out, dim=1)
    return integrate(d_mu, mu0), integrate(d_L, Lp0)


# ------------------------------------------------------------------------ warp

def resize_flow(flow: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Resample a sampling grid (B, h0, w0, 2) to (B, h, w, 2).  The displacement
    (flow - identity) is interpolated bilinearly and added to the identity grid of
    the new size, so the identity flow stays exactly the identity at every size."""
    h0, w0 = flow.shape[1:3]
    if (h0, w0) == (h, w):
        return flow
    disp = (flow - make_grid(h0, w0, flow.device, flow.dtype)).permute(0, 3, 1, 2)
    disp = F.interpolate(disp, size=(h, w), mode="bilinear", align_corners=ALIGN_CORNERS)
    return disp.permute(0, 2, 3, 1) + make_grid(h, w, flow.device, flow.dtype)


def warp(features: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Backward warp: out(z) = features(flow(z)).  features (B or 1, C, H, W), flow
    (B, h, w, 2) in grid coordinates, resized to (H, W) when needed; a batch-1
    `features` is expanded against B flows.  Outside the image samples are 0."""
    b = flow.shape[0]
    if features.shape[0] != b:
        if features.shape[0] != 1:
            raise ValueError(f"warp: features batch {features.shape[0]} vs flow batch {b}")
        features = features.expand(b, *features.shape[1:])
    flow = resize_flow(flow, *features.shape[2:])
    return F.grid_sample(features, flow.to(features.dtype), mode="bilinear",
                         padding_mode="zeros", align_corners=ALIGN_CORNERS)


def regions_to_pixels(mu: torch.Tensor, cov: torch.Tensor, width: int, height: int):
    """Grid coordinates in [-1, 1] to continuous pixel coordinates (origin at the top-left
    corner of the image, pixel (c, r) covering [c, c+1) x [r, r+1))."""
    scale = torch.tensor([width / 2.0, height / 2.0], dtype=mu.dtype, device=mu.device)
    mu_px = (mu + 1.0) * scale
    cov_px = cov * (scale[:, None] * scale[None, :])
    return mu_px, cov_px

