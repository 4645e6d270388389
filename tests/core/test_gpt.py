"""Co-Speech GPT: the cross-conditional mask, the loss, cached and windowed generation."""
import math

import pytest
import torch

from core.config import paper, tiny
from core.models.gpt import CoSpeechGPT


pytestmark = pytest.mark.usefixtures("one_thread")


def _model(seed=0):
    torch.manual_seed(seed)
    return CoSpeechGPT(tiny()).eval()


def _inputs(m, B=2, t=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    t = m.block_size if t is None else t
    mu = torch.randint(0, m.M, (B, t), generator=g)
    L = torch.randint(0, m.M, (B, t), generator=g)
    onset = torch.randn(B, t, m.onset_dim, generator=g)
    return mu, L, onset


def test_mask_no_stream_sees_the_future_all_see_the_present():
    m = _model()
    mu, L, onset = _inputs(m)
    t = mu.shape[1]
    with torch.no_grad():
        base_mu, base_L = m(mu, L, onset)
        for j in range(t):
            for stream in ("audio", "mu", "L"):
                mu2, L2, on2 = mu.clone(), L.clone(), onset.clone()
                if stream == "audio":
                    on2[:, j] += torch.randn_like(on2[:, j])
                elif stream == "mu":
                    mu2[:, j] = (mu2[:, j] + 1) % m.M
                else:
                    L2[:, j] = (L2[:, j] + 1) % m.M
                lm, ll = m(mu2, L2, on2)
                torch.testing.assert_close(lm[:, :j], base_mu[:, :j], rtol=0, atol=1e-6)
                torch.testing.assert_close(ll[:, :j], base_L[:, :j], rtol=0, atol=1e-6)
                changed = max((lm[:, j] - base_mu[:, j]).abs().max(), (ll[:, j] - base_L[:, j]).abs().max())
                assert changed > 1e-4, (j, stream)


def test_loss_at_init_is_about_log_M():
    m = _model()
    mu, L, onset = _inputs(m, B=4)
    loss = m.loss(mu, L, onset)
    assert torch.isfinite(loss)
    # eq. 3 sums the two streams' cross-entropies: 2 log M, each stream about log M
    assert abs(loss.item() - 2 * math.log(m.M)) < 0.1 * 2 * math.log(m.M)
    lm, ll = m(mu[:, :-1], L[:, :-1], onset[:, 1:])
    ce_mu = torch.nn.functional.cross_entropy(lm.reshape(-1, m.M), mu[:, 1:].reshape(-1))
    ce_L = torch.nn.functional.cross_entropy(ll.reshape(-1, m.M), L[:, 1:].reshape(-1))
    assert abs(ce_mu.item() - math.log(m.M)) < 0.1 * math.log(m.M)
    torch.testing.assert_close(loss, ce_mu + ce_L)
    m.train()
    m.loss(mu, L, onset).backward()
    assert m.tok_emb_mu.weight.grad is not None and m.cond_emb.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("n", [1, 5, 12])
def test_cached_generation_equals_recomputation(n):
    m = _model()
    assert n <= m.block_size
    _, _, onset = _inputs(m, t=n)
    a = m.generate(onset, 3, torch.tensor([4, 5]))
    b = m.generate(onset, 3, torch.tensor([4, 5]), use_cache=False)
    assert a[0].shape == (2, n) and a[1].shape == (2, n)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert (a[0][:, 0] == 3).all() and torch.equal(a[1][:, 0], torch.tensor([4, 5]))
    if n > 1:
        # greedy steps really are the argmax of the full forward pass
        lm, ll = m(a[0][:, :-1], a[1][:, :-1], onset[:, 1:])
        assert torch.equal(lm.argmax(-1), a[0][:, 1:]) and torch.equal(ll.argmax(-1), a[1][:, 1:])


def test_windowed_generation():
    m = _model()
    bs = m.block_size
    n = 3 * bs + 5
    _, _, onset = _inputs(m, t=n)
    mu, L = m.generate(onset, 0, 1)
    assert mu.shape == (2, n) and L.shape == (2, n)
    assert int(mu.min()) >= 0 and int(mu.max()) < m.M
    mu1, L1 = m.generate(onset[:, :bs], 0, 1)
    assert torch.equal(mu[:, :bs], mu1) and torch.equal(L[:, :bs], L1)
    ref = m.generate(onset, 0, 1, use_cache=False)
    assert torch.equal(mu, ref[0]) and torch.equal(L, ref[1])
    # the second window starts from the last bs - hop codes of the first one
    hop = bs // 2
    lm, ll = m(mu[:, hop:hop + bs - 1], L[:, hop:hop + bs - 1], onset[:, hop + 1:hop + bs])
    assert torch.equal(lm.argmax(-1)[:, bs - hop - 1:], mu[:, bs:hop + bs])
    assert torch.equal(ll.argmax(-1)[:, bs - hop - 1:], L[:, bs:hop + bs])


def test_seeded_sampling():
    m = _model()
    _, _, onset = _inputs(m, t=20)

    def run(seed, **kw):
        return m.generate(onset, 0, 0, greedy=False, temperature=1.0, top_k=50,
                          generator=torch.Generator().manual_seed(seed), **kw)

    a, b, c = run(1), run(1), run(2)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert not (torch.equal(a[0], c[0]) and torch.equal(a[1], c[1]))
    d = run(1, use_cache=False)
    assert torch.equal(a[0], d[0]) and torch.equal(a[1], d[1])


def test_generation_cost_is_linear():
    m = _model()
    bs, hop = m.block_size, m.block_size // 2
    calls, tokens = [], []
    for w in (0, 2, 4, 8):
        n = bs + w * hop
        _, _, onset = _inputs(m, B=1, t=n)
        m.forward_calls = m.tokens_processed = 0
        m.generate(onset, 0, 0)
        calls.append(m.forward_calls)
        tokens.append(m.tokens_processed)
    # one incremental call per new code, plus one prefix call per later window
    assert calls[0] == bs - 1
    assert calls == [bs - 1 + w * (hop + 1) for w in (0, 2, 4, 8)]
    assert tokens[1] - tokens[0] == tokens[2] - tokens[1]
    assert tokens[3] - tokens[2] == 2 * (tokens[2] - tokens[1])
    assert tokens[3] <= 3 * 2 * (bs + 8 * hop)


def test_paper_preset_size():
    cfg = paper()
    m = CoSpeechGPT(cfg)
    assert len(m.blocks) == 12
    assert m.n_embd == 768 and m.tok_emb_mu.embedding_dim == 768
    assert all(b.attn.n_head == 12 for b in m.blocks)
    assert all(b.attn.dropout == 0.1 for b in m.blocks) and m.drop.p == 0.1
    assert m.tok_emb_mu.num_embeddings == 512 and m.tok_emb_L.num_embeddings == 512
    assert m.head_mu[1].out_features == 512 and m.head_L[1].out_features == 512
    assert m.cond_emb.in_features == 426 == cfg.audio.onset_dim
    assert m.pos_emb.shape == (1, 3 * 12, 768)
    n_params = sum(p.numel() for p in m.parameters())
    assert 80e6 < n_params < 110e6
