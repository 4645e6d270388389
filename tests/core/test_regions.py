"""The motion representation: Theorem 1 (C <-> L) as properties over many random SPD
matrices, the MRAA affine and its sign convention, heatmap moments, deltas, warp."""
import math

import pytest
import torch

from core import regions as R

N = 10_000


def random_spd(n=N, seed=0, dtype=torch.float64):
    """Half: rotated ellipses with scales 1e-4..1 and axis ratios down to 1e-4 (very
    thin); half: A A^T + eps I with varied scales."""
    g = torch.Generator().manual_seed(seed)
    m = n // 2
    lam1 = 10 ** (-4 * torch.rand(m, generator=g, dtype=torch.float64))
    lam2 = lam1 * 10 ** (-4 * torch.rand(m, generator=g, dtype=torch.float64))
    t = 2 * math.pi * torch.rand(m, generator=g, dtype=torch.float64)
    u = torch.stack([torch.stack([t.cos(), -t.sin()], -1), torch.stack([t.sin(), t.cos()], -1)], -2)
    c1 = u @ torch.diag_embed(torch.stack([lam1, lam2], -1)) @ u.mT
    a = torch.randn(n - m, 2, 2, generator=g, dtype=torch.float64)
    a = a * 10 ** (-2 * torch.rand(n - m, 1, 1, generator=g, dtype=torch.float64))
    c2 = a @ a.mT + 1e-6 * torch.eye(2, dtype=torch.float64)
    c = torch.cat([c1, c2])
    return (0.5 * (c + c.mT)).to(dtype)


def rel_err(x, y):
    return ((x - y).flatten(-2).abs().amax(-1) / y.flatten(-2).abs().amax(-1)).max().item()


# ---------------------------------------------------------------------- grid

def test_make_grid_pixel_centres():
    g = R.make_grid(3, 4)
    assert g.shape == (3, 4, 2)
    assert torch.allclose(g[0, :, 0], torch.tensor([-0.75, -0.25, 0.25, 0.75]))
    assert torch.allclose(g[:, 0, 1], torch.tensor([-2 / 3, 0.0, 2 / 3]))
    assert torch.all(g[..., 0] == g[0:1, :, 0]) and torch.all(g[..., 1] == g[:, 0:1, 1])


# ----------------------------------------------------------------- Theorem 1

def test_cholesky_reconstructs_and_is_lower_positive():
    c = random_spd()
    lp = R.cov_to_L(c)
    assert lp.shape == (N, 3)
    L = R.L_matrix(lp)
    assert torch.all(L[..., 0, 1] == 0)
    assert torch.all(lp[:, 0] > 0) and torch.all(lp[:, 2] > 0)
    rec = L @ L.mT
    assert (rec - c).abs().max() < 1e-12
    assert rel_err(rec, c) < 1e-8
    # the inverse map without constraint is exact, with the paper's constraint it is
    # off by the 1e-5 added to the diagonal only
    assert torch.allclose(R.L_to_cov(lp, constrain=False), c, rtol=0, atol=1e-12)
    err = (R.L_to_cov(lp) - c).flatten(-2).abs().amax(-1)
    assert torch.all(err <= 2.1e-5 * lp.abs().amax(-1) + 1e-9)


def test_cholesky_float32_reconstructs_to_1e5():
    c = random_spd(dtype=torch.float32)
    L = R.L_matrix(R.cov_to_L(c))
    assert (L @ L.mT - c).abs().max() < 1e-5


def test_cholesky_uniqueness():
    c = random_spd(2000, seed=1)
    lp = R.cov_to_L(c)
    L = R.L_matrix(lp)
    g = torch.Generator().manual_seed(2)
    # another factor: negated diagonal entries (still lower triangular) or rotated
    signs = torch.tensor([[-1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]], dtype=torch.float64)
    s = signs[torch.randint(0, 3, (len(c),), generator=g)]
    f_sign = L @ torch.diag_embed(s)
    t = 0.1 + 2.9 * torch.rand(len(c), generator=g, dtype=torch.float64)
    rot = torch.stack([torch.stack([t.cos(), -t.sin()], -1), torch.stack([t.sin(), t.cos()], -1)], -2)
    f_rot = L @ rot
    for f in (f_sign, f_rot):
        assert ((f - L).flatten(-2).abs().amax(-1) > 1e-3 * L.flatten(-2).abs().amax(-1)).all()
        back = R.cov_to_L(f @ f.mT)
        assert torch.allclose(back, lp, rtol=1e-6, atol=1e-12)
    # the negated-diagonal triple itself, through L_to_cov without the constraint
    neg = torch.stack([-lp[:, 0], -lp[:, 1], lp[:, 2]], -1)
    assert torch.allclose(R.cov_to_L(R.L_to_cov(neg, constrain=False)), lp, rtol=1e-6, atol=1e-12)
    # and the canonical L is a fixed point
    assert torch.allclose(R.cov_to_L(R.L_to_cov(lp, constrain=False)), lp, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gradients_finite_including_singular(dtype):
    c = random_spd(2000, seed=3, dtype=dtype)
    v = torch.randn(500, 2, 1, dtype=dtype)
    singular = torch.cat([v @ v.mT,                                   # rank 1
                          v @ v.mT + 1e-12 * torch.eye(2, dtype=dtype),
                          torch.zeros(4, 2, 2, dtype=dtype),
                          1e-3 * torch.eye(2, dtype=dtype).expand(4, 2, 2)])   # isotropic
    for cc in (c, singular):
        x = cc.clone().requires_grad_(True)
        lp = R.cov_to_L(x)
        loss = (lp ** 2).sum() + lp.sum() + R.L_to_cov(lp).sum() + R.cov_to_affine(x).sum()
        loss.backward()
        assert torch.isfinite(lp).all()
        assert torch.isfinite(x.grad).all()
        y = torch.randn(len(cc), 3, dtype=dtype, requires_grad=True)
        R.L_to_cov(y).pow(2).sum().backward()
        assert torch.isfinite(y.grad).all()


def test_positive_L_any_raw_triple_is_valid():
    raw = torch.randn(N, 3) * 10
    raw[:100] = -raw[:100].abs()
    lp = R.positive_L(raw)
    assert torch.all(lp[:, 0] >= 1e-5) and torch.all(lp[:, 2] >= 1e-5)
    assert torch.equal(lp[:, 1], raw[:, 1])
    c = R.L_to_cov(raw.double())
    assert torch.all(torch.linalg.eigvalsh(c) > 0)
    # already-constrained values from ReLU: positive entries shift by exactly 1e-5
    assert torch.allclose(R.positive_L(torch.tensor([0.5, -2.0, 0.25])),
                          torch.tensor([0.5 + 1e-5, -2.0, 0.25 + 1e-5]))


# -------------------------------------------------------------------- affine

def test_affine_factorises_and_sign_convention():
    c = random_spd()
    a = R.cov_to_affine(c)
    assert rel_err(a @ a.mT, c) < 1e-5
    s1 = a[..., 0].norm(dim=-1)
    s2 = a[..., 1].norm(dim=-1)
    assert torch.all(s1 >= s2 * (1 - 1e-9))                            # descending, as SVD
    u = a / torch.stack([s1, s2], -1)[..., None, :]
    assert torch.allclose(torch.linalg.det(u), torch.ones(N, dtype=c.dtype), atol=1e-9)
    assert torch.all(u[..., 0, 0] >= 0)
    # same factor as an SVD, up to the sign of each column
    U, S, _ = torch.linalg.svd(c)
    ref = U * S.sqrt()[..., None, :]
    aniso = S[:, 0] > S[:, 1] * (1 + 1e-3)
    col_sign = torch.sign((ref * a).sum(-2, keepdim=True))
    assert rel_err((ref * col_sign)[aniso], a[aniso]) < 1e-5


def test_affine_float32_and_sign_stable_under_perturbation():
    c = random_spd(dtype=torch.float32)
    a = R.cov_to_affine(c)
    assert rel_err(a @ a.mT, c) < 1e-4
    u00 = a[..., 0, 0] / a[..., 0].norm(dim=-1)
    assert torch.all(u00 >= 0)
    ev = torch.linalg.eigvalsh(c.double())
    # away from the two places no continuous sign exists (major axis vertical,
    # isotropic C) a tiny perturbation leaves A (nearly) unchanged: no sign flips
    ok = (u00 > 0.05) & (ev[:, 1] > 1.05 * ev[:, 0])
    assert ok.float().mean() > 0.8
    g = torch.Generator().manual_seed(5)
    for _ in range(3):
        e = 1e-5 * torch.randn(N, 2, 2, generator=g) * c.abs().amax((-2, -1), keepdim=True)
        a2 = R.cov_to_affine(c + 0.5 * (e + e.mT))
        d = (a2 - a).flatten(-2).abs().amax(-1) / a.flatten(-2).abs().amax(-1)
        assert d[ok].max() < 1e-2
        flips = (torch.sign(a2[..., 0, 0]) != torch.sign(a[..., 0, 0])) & ok
        assert not flips.any()


def test_inv2x2():
    m = torch.randn(100, 2, 2, dtype=torch.float64) + 3 * torch.eye(2, dtype=torch.float64)
    assert torch.allclose(R.inv2x2(m), torch.linalg.inv(m), atol=1e-12)


# ------------------------------------------------------------------ heatmaps

def test_heatmap_moments_of_discretised_gaussian():
    h = w = 64
    mu = torch.tensor([[[0.1, -0.2], [-0.15, 0.05]]], dtype=torch.float64)
    lp = torch.tensor([[[0.15, 0.05, 0.1], [0.08, -0.03, 0.2]]], dtype=torch.float64)
    cov = R.L_to_cov(lp, constrain=False)
    g = R.gaussian_heatmap(mu, cov, h, w)
    assert g.shape == (1, 2, h, w)
    hm = g / g.sum(dim=(-2, -1), keepdim=True)
    m2, c2 = R.heatmap_to_gaussian(hm)
    assert torch.allclose(m2, mu, atol=1e-3)
    assert torch.allclose(c2, cov, rtol=0.03, atol=3e-4)
    assert torch.equal(c2[..., 0, 1], c2[..., 1, 0])
    # unnormalised: peak value ~1 near mu
    peak = R.gaussian_heatmap(mu, cov, h, w).amax(dim=(-2, -1))
    assert torch.allclose(peak, torch.ones(1, 2, dtype=torch.float64), atol=0.05)


def test_one_hot_heatmap_gives_pixel_centre():
    hm = torch.zeros(2, 3, 8, 16)
    pix = [(0, 0), (7, 15), (3, 5), (1, 2), (6, 9), (4, 4)]
    for i, (r, c) in enumerate(pix):
        hm.view(6, 8, 16)[i, r, c] = 1.0
    mu, cov = R.heatmap_to_gaussian(hm)
    assert mu.shape == (2, 3, 2) and cov.shape == (2, 3, 2, 2)
    for i, (r, c) in enumerate(pix):
        assert torch.allclose(mu.view(6, 2)[i], torch.tensor([(2 * c + 1) / 16 - 1, (2 * r + 1) / 8 - 1]))
    assert cov.abs().max() < 1e-7


def test_gaussian_heatmap_near_singular_is_finite():
    mu = torch.zeros(1, 3, 2)
    cov = torch.stack([torch.zeros(2, 2), torch.tensor([[1.0, 1.0], [1.0, 1.0]]),
                       torch.tensor([[1e-12, 0.0], [0.0, 1e-12]])])[None]
    g = R.gaussian_heatmap(mu, cov, 16, 16)
    assert torch.isfinite(g).all() and (g >= 0).all() and (g <= 1).all()


# --------------------------------------------------------------------- deltas

def test_deltas_round_trip():
    g = torch.Generator().manual_seed(7)
    mu = torch.rand(3, 50, 20, 2, generator=g, dtype=torch.float64) * 2 - 1
    lp = torch.rand(3, 50, 20, 3, generator=g, dtype=torch.float64)
    d_mu, d_L = R.to_deltas(mu, lp)
    assert d_mu.shape == mu.shape and d_L.shape == lp.shape
    assert torch.all(d_mu[:, 0] == 0) and torch.all(d_L[:, 0] == 0)
    assert torch.equal(d_mu[:, 5], mu[:, 5] - mu[:, 4])
    mu2, lp2 = R.from_deltas(d_mu, d_L, mu[:, 0], lp[:, 0])
    assert torch.equal(mu2[:, 0], mu[:, 0]) and torch.equal(lp2[:, 0], lp[:, 0])
    assert torch.allclose(mu2, mu, rtol=0, atol=1e-12)
    assert torch.allclose(lp2, lp, rtol=0, atol=1e-12)
    # a non-zero first delta (e.g. predicted) does not move the first frame
    d_mu[:, 0] = 1.0
    assert torch.equal(R.from_deltas(d_mu, d_L, mu[:, 0], lp[:, 0])[0][:, 0], mu[:, 0])


# ----------------------------------------------------------------------- warp

def test_warp_identity_and_shift():
    x = torch.rand(2, 5, 12, 20)
    ident = R.make_grid(12, 20).expand(2, 12, 20, 2)
    assert torch.allclose(R.warp(x, ident), x, atol=1e-6)
    # identity given at another resolution is still the identity
    assert torch.allclose(R.warp(x, R.make_grid(6, 10).expand(2, 6, 10, 2)), x, atol=1e-6)
    assert torch.allclose(R.resize_flow(R.make_grid(3, 5)[None], 12, 20)[0], R.make_grid(12, 20), atol=1e-6)
    # sampling one pixel to the right shifts the content left
    shifted = ident.clone()
    shifted[..., 0] += 2 / 20
    out = R.warp(x, shifted)
    assert torch.allclose(out[..., :-1], x[..., 1:], atol=1e-6)
    assert torch.all(out[..., -1] == 0)
    # a batch-1 input broadcast against B flows
    one = R.warp(x[:1], torch.cat([ident[:1], shifted[:1]]))
    assert torch.allclose(one[0], x[0], atol=1e-6) and torch.allclose(one[1], out[0], atol=1e-6)


def test_drift_anchor_decay_bounds_accumulated_error():
    """decay < 1 (the pipeline's drift anchor) keeps a constant delta error bounded by
    d / (1 - decay) instead of growing linearly; decay = 1 is the exact cumulative sum."""
    B, T, K = 1, 400, 3
    d_mu = torch.full((B, T, K, 2), 0.01, dtype=torch.float64)
    d_L = torch.zeros(B, T, K, 3, dtype=torch.float64)
    mu0 = torch.zeros(B, K, 2, dtype=torch.float64)
    Lp0 = torch.ones(B, K, 3, dtype=torch.float64)
    from_deltas = R.from_deltas
    plain, _ = from_deltas(d_mu, d_L, mu0, Lp0)
    same, _ = from_deltas(d_mu, d_L, mu0, Lp0, decay=1.0)
    assert torch.equal(plain, same)
    assert plain[0, -1, 0, 0].item() == pytest.approx(0.01 * (T - 1))
    decay = 0.96
    anchored, L = from_deltas(d_mu, d_L, mu0, Lp0, decay=decay)
    assert torch.equal(anchored[:, 0], mu0) and torch.equal(L[:, 0], Lp0)
    assert anchored[0, 1, 0, 0].item() == pytest.approx(0.01)          # first step unchanged
    assert anchored.max().item() <= 0.01 / (1 - decay) + 1e-12
    assert anchored[0, -1, 0, 0].item() == pytest.approx(0.01 / (1 - decay), rel=1e-3)
