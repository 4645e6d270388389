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
    start = torch.full_like(mu[:, :1], m.START)
    lm, ll = m(torch.cat([start, mu[:, :-1]], 1), torch.cat([start, L[:, :-1]], 1), onset)
    ce_mu = torch.nn.functional.cross_entropy(lm.reshape(-1, m.M), mu.reshape(-1))
    ce_L = torch.nn.functional.cross_entropy(ll.reshape(-1, m.M), L.reshape(-1))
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
    a = m.generate(onset)
    b = m.generate(onset, use_cache=False)
    assert a[0].shape == (2, n) and a[1].shape == (2, n)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert int(a[0].max()) < m.M and int(a[1].max()) < m.M      # START is never generated
    # greedy steps really are the argmax of the full forward pass from the start token
    lm, ll = m(m.shifted(a[0]), m.shifted(a[1]), onset)
    assert torch.equal(lm.argmax(-1), a[0]) and torch.equal(ll.argmax(-1), a[1])


def test_first_code_follows_the_audio():
    """The first code is predicted (after START) from the audio of step 0."""
    m = _model()
    _, _, onset = _inputs(m, B=1, t=4)
    lm0, _ = m(torch.full((1, 1), m.START), torch.full((1, 1), m.START), onset[:, :1])
    other = onset.clone()
    other[:, 0] += 3.0 * torch.randn_like(other[:, 0])
    lm1, _ = m(torch.full((1, 1), m.START), torch.full((1, 1), m.START), other[:, :1])
    assert (lm0 - lm1).abs().max() > 1e-3
    assert m.generate(onset)[0][0, 0] == lm0[0, 0].argmax()


def test_windowed_generation():
    m = _model()
    bs = m.block_size
    n = 3 * bs + 5
    _, _, onset = _inputs(m, t=n)
    mu, L = m.generate(onset)
    assert mu.shape == (2, n) and L.shape == (2, n)
    assert int(mu.min()) >= 0 and int(mu.max()) < m.M
    mu1, L1 = m.generate(onset[:, :bs])
    assert torch.equal(mu[:, :bs], mu1) and torch.equal(L[:, :bs], L1)
    ref = m.generate(onset, use_cache=False)
    assert torch.equal(mu, ref[0]) and torch.equal(L, ref[1])
    # the second window: START, then the last bs - hop codes of the first one as its prefix
    hop = bs // 2
    w = slice(hop, hop + bs)
    lm, ll = m(m.shifted(mu[:, w]), m.shifted(L[:, w]), onset[:, w])
    assert torch.equal(lm.argmax(-1)[:, bs - hop:], mu[:, bs:hop + bs])
    assert torch.equal(ll.argmax(-1)[:, bs - hop:], L[:, bs:hop + bs])


def test_seeded_sampling():
    m = _model()
    _, _, onset = _inputs(m, t=20)

    def run(seed, **kw):
        return m.generate(onset, greedy=False, temperature=1.0, top_k=50,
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
        m.generate(onset)
        calls.append(m.forward_calls)
        tokens.append(m.tokens_processed)
    # one incremental call per new code, plus one prefix call per later window
    assert calls[0] == bs
    assert calls == [bs + w * (hop + 1) for w in (0, 2, 4, 8)]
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
    # the 512 codes of each codebook plus the start token
    assert m.tok_emb_mu.num_embeddings == 513 and m.tok_emb_L.num_embeddings == 513 and m.START == 512
    assert m.head_mu[1].out_features == 512 and m.head_L[1].out_features == 512
    assert m.cond_emb.in_features == 426 == cfg.audio.onset_dim
    assert m.pos_emb.shape == (1, 3 * 12, 768)
    n_params = sum(p.numel() for p in m.parameters())
    assert 80e6 < n_params < 110e6


def test_reference_condition_changes_the_logits_and_mean_reference_is_none():
    m = _model()
    K = m.K
    mu, L, onset = _inputs(m)
    g = torch.Generator().manual_seed(5)
    mean, std = torch.randn(5 * K, generator=g), torch.rand(5 * K, generator=g) + 0.5
    m.set_normalisation(mean, std)
    with torch.no_grad():
        none_mu, _ = m(mu, L, onset)
        at_mean, _ = m(mu, L, onset, mean.view(1, K, 5).expand(2, K, 5))
        torch.testing.assert_close(at_mean, none_mu)           # None = the mean reference
        ref = mean.view(1, K, 5) + std.view(1, K, 5) * torch.randn(2, K, 5, generator=g)
        a_mu, _ = m(mu, L, onset, ref)
        b_mu, _ = m(mu, L, onset, ref[[1, 0]])
    assert (a_mu - none_mu).abs().max() > 1e-3
    # each clip reads its own reference (row 0 of the swapped batch = clip 0 with ref 1)
    torch.testing.assert_close(b_mu[0], m(mu[[0]], L[[0]], onset[[0]], ref[[1]])[0][0], rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="ref must be"):
        m(mu, L, onset, torch.zeros(2, K + 1, 5))
    m.train()
    m.loss(mu, L, onset, ref).backward()
    assert m.ref_emb.weight.grad.abs().sum() > 0


def test_cached_windowed_generation_with_a_reference():
    m = _model()
    n = 2 * m.block_size + 3
    _, _, onset = _inputs(m, t=n)
    ref = torch.randn(2, m.K, 5, generator=torch.Generator().manual_seed(2))
    a = m.generate(onset, ref=ref)
    b = m.generate(onset, ref=ref, use_cache=False)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    c = m.generate(onset)
    assert not (torch.equal(a[0], c[0]) and torch.equal(a[1], c[1]))
