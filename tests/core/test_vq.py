"""VQ-Motion Extractor: shapes, straight-through gradients, loss terms, dead-code reset."""
import dataclasses

import pytest
import torch

from core.config import tiny
from core.models.vq import Quantizer, VQMotion


pytestmark = pytest.mark.usefixtures("one_thread")


def _batch(cfg, B=2, T=96, seed=0):
    g = torch.Generator().manual_seed(seed)
    K = cfg.num_regions
    return torch.randn(B, 2 * K, T, generator=g), torch.randn(B, 3 * K, T, generator=g)


def test_shapes_and_code_range():
    cfg = tiny()
    torch.manual_seed(0)
    vq = VQMotion(cfg)
    d_mu, d_L = _batch(cfg)
    z_mu, z_L = vq.encode(d_mu, d_L)
    assert z_mu.shape == (2, cfg.vq.code_dim, 12) and z_L.shape == (2, cfg.vq.code_dim, 12)
    codes_mu, codes_L, z_q_mu, z_q_L = vq.quantize(z_mu, z_L)
    assert codes_mu.shape == (2, 12) and codes_mu.dtype == torch.long
    assert z_q_mu.shape == z_mu.shape
    r_mu, r_L = vq.decode_codes(codes_mu, codes_L)
    assert r_mu.shape == d_mu.shape and r_L.shape == d_L.shape
    out = vq(d_mu, d_L)
    assert out["recon_mu"].shape == d_mu.shape and out["recon_L"].shape == d_L.shape
    for c in (out["codes_mu"], out["codes_L"]):
        assert c.shape == (2, 12) and int(c.min()) >= 0 and int(c.max()) < cfg.vq.codebook_size
    assert torch.isfinite(out["loss"])
    assert set(out["parts"]) >= {"recon_mu", "codebook_mu", "commit_mu", "recon_L", "codebook_L", "commit_L"}
    # decode_codes agrees with the forward pass (z_q forward value = codebook entries)
    torch.testing.assert_close(vq.decode_codes(out["codes_mu"], out["codes_L"])[0], out["recon_mu"])


def test_straight_through_and_codebook_gradient():
    cfg = tiny()
    torch.manual_seed(0)
    vq = VQMotion(cfg)
    d_mu, d_L = _batch(cfg)
    z_mu, z_L = vq.encode(d_mu, d_L)
    _, z_q_mu, cb_loss, _ = vq.quant_mu(z_mu)
    recon = vq.dec_mu(z_q_mu)
    torch.nn.functional.l1_loss(recon, d_mu).backward(retain_graph=True)
    for p in vq.enc_mu.parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0
    assert vq.quant_mu.codebook.grad is None or vq.quant_mu.codebook.grad.abs().sum() == 0
    vq.zero_grad()
    cb_loss.backward()
    assert vq.quant_mu.codebook.grad is not None and vq.quant_mu.codebook.grad.abs().sum() > 0
    # the codebook term does not reach the encoder (sg[z_e])
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in vq.enc_mu.parameters())


def test_beta_enters_the_loss():
    cfg = tiny()
    d_mu, d_L = _batch(cfg)
    torch.manual_seed(0)
    a = VQMotion(cfg).eval()
    cfg2 = dataclasses.replace(cfg, vq=dataclasses.replace(cfg.vq, beta=0.5))
    b = VQMotion(cfg2).eval()
    b.load_state_dict(a.state_dict())
    la, lb = a(d_mu, d_L), b(d_mu, d_L)
    assert abs(la["loss"].item() - lb["loss"].item()) > 1e-6
    p = la["parts"]
    expect = (p["recon_mu"] + p["codebook_mu"] + 0.1 * p["commit_mu"]
              + p["recon_L"] + p["codebook_L"] + 0.1 * p["commit_L"])
    torch.testing.assert_close(la["loss"].detach(), expect)


def test_dead_code_reset_changes_only_dead_entries():
    torch.manual_seed(0)
    q = Quantizer(16, 8)
    q.train()
    z = torch.randn(2, 8, 6)
    codes, _, _, _ = q(z)
    used = torch.zeros(16, dtype=torch.bool)
    used[codes.reshape(-1)] = True
    assert q.hits.sum() == 12 and q.usage.sum() > 0
    before = q.codebook.detach().clone()
    z_flat = Quantizer.flatten(torch.randn(4, 8, 6) * 3)
    n = q.reset_dead_codes(z_flat, threshold=1.0, generator=torch.Generator().manual_seed(0))
    after = q.codebook.detach()
    assert n == int((~used).sum()) > 0
    assert torch.equal(after[used], before[used])
    assert (after[~used] != before[~used]).any(dim=1).all()
    # the new entries are encoder outputs of the batch
    for row in after[~used]:
        assert (z_flat == row).all(dim=1).any()
    assert q.hits.sum() == 0
    assert "usage" in q.state_dict() and "hits" in q.state_dict()


def test_vq_reset_and_encode_codes_do_not_count():
    cfg = tiny()
    torch.manual_seed(0)
    vq = VQMotion(cfg).train()
    d_mu, d_L = _batch(cfg)
    vq(d_mu, d_L)
    n_mu, n_L = vq.reset_dead_codes(d_mu, d_L)
    assert 0 < n_mu < cfg.vq.codebook_size and 0 < n_L < cfg.vq.codebook_size
    vq.eval()
    hits = vq.quant_mu.hits.clone()
    c_mu, c_L = vq.encode_codes(d_mu, d_L)
    assert c_mu.shape == (2, cfg.codes_per_clip) and c_L.dtype == torch.long
    assert torch.equal(vq.quant_mu.hits, hits)     # the GPT's targets do not count as use


def test_normalisation_makes_the_vq_scale_free():
    """Deltas a thousand times smaller with a scale a thousand times smaller give the
    same codes, losses and (scaled) reconstructions."""
    cfg = tiny()
    torch.manual_seed(0)
    vq = VQMotion(cfg)
    d_mu, d_L = _batch(cfg)
    s_mu = torch.rand(2 * cfg.num_regions) + 0.5
    s_L = torch.rand(3 * cfg.num_regions) + 0.5
    vq.set_normalisation(s_mu, s_L)
    a = vq(d_mu * s_mu[:, None], d_L * s_L[:, None])
    vq.set_normalisation(s_mu * 1e-3, s_L * 1e-3)
    b = vq(d_mu * s_mu[:, None] * 1e-3, d_L * s_L[:, None] * 1e-3)
    assert torch.equal(a["codes_mu"], b["codes_mu"]) and torch.equal(a["codes_L"], b["codes_L"])
    torch.testing.assert_close(a["loss"], b["loss"])
    torch.testing.assert_close(a["recon_mu"] * 1e-3, b["recon_mu"])
    # decode_codes is in grid units, i.e. multiplied by the scale
    r_mu, _ = vq.decode_codes(b["codes_mu"], b["codes_L"])
    torch.testing.assert_close(r_mu, b["recon_mu"])
    assert vq.state_dict()["scale_mu"].shape == (2 * cfg.num_regions,)
    vq.set_normalisation(torch.zeros(2 * cfg.num_regions), torch.zeros(3 * cfg.num_regions))
    assert float(vq.scale_mu.min()) >= 0.99 * VQMotion.SCALE_FLOOR   # a still channel is not blown up
