"""Co-Speech GPT (main paper section 3.3, supplement B): a cross-conditional GPT in the
style of Bailando that predicts the next d_mu and d_L codes from the previous codes and
the audio onset features.

Details: docs/ARCHITECTURE.md, "core/models/gpt.py".
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import ModelConfig


class SelfAttention(nn.Module):
    """Multi-head attention with an explicit boolean mask and an optional KV cache."""

    def __init__(self, n_embd: int, n_head: int, dropout: float):
        super().__init__()
        self.n_head = n_head
        self.qkv = nn.Linear(n_embd, 3 * n_embd)
        self.proj = nn.Linear(n_embd, n_embd)
        self.dropout = dropout
        self.resid_drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor, kv: list | None = None) -> torch.Tensor:
        """x (B, N, C); mask (N, N_keys) bool, True = may attend; kv: [k, v] of the
        cached tokens (or [None, None]), extended in place with this call's keys."""
        B, N, C = x.shape
        h = self.n_head
        q, k, v = self.qkv(x).split(C, dim=2)
        q = q.view(B, N, h, C // h).transpose(1, 2)
        k = k.view(B, N, h, C // h).transpose(1, 2)
        v = v.view(B, N, h, C // h).transpose(1, 2)
        if kv is not None:
            if kv[0] is not None:
                k = torch.cat([kv[0], k], dim=2)
                v = torch.cat([kv[1], v], dim=2)
            kv[0], kv[1] = k, v
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                           dropout_p=self.dropout if self.training else 0.0)
        y = y.transpose(1, 2).reshape(B, N, C)
        return self.resid_drop(self.proj(y))


class Block(nn.Module):
    """Pre-LN transformer block."""

    def __init__(self, n_embd: int, n_head: int, dropout: float):
        super().__init__()
        self.ln1 = nn.LayerNorm(n_embd)
        self.attn = SelfAttention(n_embd, n_head, dropout)
        self.ln2 = nn.LayerNorm(n_embd)
        self.mlp = nn.Sequential(nn.Linear(n_embd, 4 * n_embd), nn.GELU(),
                                 nn.Linear(4 * n_embd, n_embd), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor, mask: torch.Tensor, kv: list | None = None) -> torch.Tensor:
        x = x + self.attn(self.ln1(x), mask, kv)
        return x + self.mlp(self.ln2(x))


class KVCache:
    """Keys and values of every layer for the tokens fed so far, and their steps."""

    def __init__(self, n_layer: int):
        self.layers = [[None, None] for _ in range(n_layer)]
        self.steps: torch.Tensor | None = None


class CoSpeechGPT(nn.Module):
    def __init__(self, cfg: ModelConfig, onset_dim: int | None = None):
        super().__init__()
        g = cfg.gpt
        if g.block_size < 2:
            raise ValueError("gpt.block_size must be at least 2")
        self.cfg = cfg
        self.block_size = g.block_size
        self.M = cfg.vq.codebook_size
        self.onset_dim = cfg.audio.onset_dim if onset_dim is None else onset_dim
        self.n_embd = g.n_embd
        self.cond_emb = nn.Linear(self.onset_dim, g.n_embd)
        self.K = cfg.num_regions
        self.ref_emb = nn.Linear(5 * self.K, g.n_embd)
        self.register_buffer("ref_mean", torch.zeros(5 * self.K))
        self.register_buffer("ref_std", torch.ones(5 * self.K))
        self.START = self.M                   # the start token of both code streams
        self.tok_emb_mu = nn.Embedding(self.M + 1, g.n_embd)
        self.tok_emb_L = nn.Embedding(self.M + 1, g.n_embd)
        self.pos_emb = nn.Parameter(torch.zeros(1, 3 * g.block_size, g.n_embd))
        self.drop = nn.Dropout(g.dropout)
        self.blocks = nn.ModuleList([Block(g.n_embd, g.n_head, g.dropout) for _ in range(g.n_layer)])
        self.head_mu = nn.Sequential(nn.LayerNorm(g.n_embd), nn.Linear(g.n_embd, self.M, bias=False))
        self.head_L = nn.Sequential(nn.LayerNorm(g.n_embd), nn.Linear(g.n_embd, self.M, bias=False))
        self.apply(self._init_weights)
        nn.init.normal_(self.pos_emb, std=0.02)
        for name, p in self.named_parameters():
            if name.endswith("attn.proj.weight") or name.endswith("mlp.2.weight"):
                nn.init.normal_(p, std=0.02 / math.sqrt(2 * g.n_layer))
        # work counters (not state): transformer calls and tokens pushed through them
        self.forward_calls = 0
        self.tokens_processed = 0

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, std=0.02)

    @torch.no_grad()
    def set_normalisation(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Per-channel mean and std (5K,) of the reference regions (mu 2, Lp 3 per region)."""
        self.ref_mean.copy_(torch.as_tensor(mean, dtype=self.ref_mean.dtype).reshape(-1))
        self.ref_std.copy_(torch.as_tensor(std, dtype=self.ref_std.dtype).reshape(-1).clamp_min(1e-6))

    def ref_embedding(self, ref: torch.Tensor | None, B: int) -> torch.Tensor:
        """Reference regions (B, K, 5) (or (K, 5), or None) -> (B, 1, n_embd)."""
        w = self.ref_emb.weight
        if ref is None:
            return self.ref_emb.bias.view(1, 1, -1).expand(B, 1, -1)
        ref = torch.as_tensor(ref).to(device=w.device, dtype=w.dtype)
        if ref.dim() == 2:
            ref = ref[None]
        if ref.dim() != 3 or ref.shape[1:] != (self.K, 5) or ref.shape[0] not in (1, B):
            raise ValueError(f"ref must be ({B}, {self.K}, 5), got {tuple(ref.shape)}")
        x = (ref.reshape(ref.shape[0], -1) - self.ref_mean) / self.ref_std
        return self.ref_emb(x).unsqueeze(1).expand(B, 1, -1)

    # --- the transformer over one (part of a) sequence -----------------------------------
    def _embed(self, codes_mu: torch.Tensor, codes_L: torch.Tensor, onset: torch.Tensor,
               start: int, ref_e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Tokens of stream positions start .. start+t-1 -> x (B, 3t, C) in the order
        [audio, mu, L], and the step index of each token (3t,); ref_e (B, 1, C) is the
        reference embedding added to the audio tokens."""
        t = codes_mu.shape[1]
        bs = self.block_size
        if start + t > bs:
            raise ValueError(f"at most block_size = {bs} steps per window, "
                             f"got positions up to {start + t - 1}")
        pos = torch.arange(start, start + t, device=codes_mu.device)
        a = self.cond_emb(onset) + ref_e + self.pos_emb[:, pos]
        m = self.tok_emb_mu(codes_mu) + self.pos_emb[:, bs + pos]
        ll = self.tok_emb_L(codes_L) + self.pos_emb[:, 2 * bs + pos]
        return self.drop(torch.cat([a, m, ll], dim=1)), pos.repeat(3)

    def _run(self, x: torch.Tensor, steps: torch.Tensor, cache: KVCache | None = None):
        """Transformer + heads.  The mask comes from step indices: a query of step i may
        attend to a key of step j iff j <= i (cached keys included)."""
        key_steps = steps if cache is None or cache.steps is None else torch.cat([cache.steps, steps])
        mask = key_steps[None, :] <= steps[:, None]
        for i, blk in enumerate(self.blocks):
            x = blk(x, mask, None if cache is None else cache.layers[i])
        if cache is not None:
            cache.steps = key_steps
        self.forward_calls += 1
        self.tokens_processed += x.shape[1]
        t = x.shape[1] // 3
        return self.head_mu(x[:, t:2 * t]), self.head_L(x[:, 2 * t:])

    def forward(self, codes_mu: torch.Tensor, codes_L: torch.Tensor, onset: torch.Tensor,
                ref: torch.Tensor | None = None):
        """Input codes (B, t) long (position j: the codes of step j-1, START at j = 0),
        onset (B, t, onset_dim) of steps 0..t-1, t <= block_size; ref (B, K, 5) the
        reference regions (None: the mean reference).
        -> (logits_mu, logits_L), each (B, t, M); position j predicts the codes of step j."""
        B, t = codes_mu.shape
        if codes_L.shape != (B, t) or onset.shape != (B, t, self.onset_dim):
            raise ValueError(f"expected codes (B, t) and onset (B, t, {self.onset_dim}); got "
                             f"{tuple(codes_mu.shape)}, {tuple(codes_L.shape)}, {tuple(onset.shape)}")
        x, steps = self._embed(codes_mu, codes_L, onset, 0, self.ref_embedding(ref, B))
        return self._run(x, steps)

    def shifted(self, codes: torch.Tensor) -> torch.Tensor:
        """Codes (B, t) of steps 0..t-1 -> the input codes (B, t): START, codes[:, :-1]."""
        start = torch.full_like(codes[:, :1], self.START)
        return torch.cat([start, codes[:, :-1]], dim=1)

    def loss(self, codes_mu: torch.Tensor, codes_L: torch.Tensor, onset: torch.Tensor,
             ref: torch.Tensor | None = None) -> torch.Tensor:
        """Supplement eq. 3 on whole clips: codes (B, T') and onset (B, T', D) of the same
        steps, ref (B, K, 5) the clips' first-frame regions.  Mean over the T' steps of
        CE(d_mu) + CE(d_L), so about 2 log M at initialisation."""
        logits_mu, logits_L = self.forward(self.shifted(codes_mu), self.shifted(codes_L), onset, ref)
        ce_mu = F.cross_entropy(logits_mu.reshape(-1, self.M), codes_mu.reshape(-1))
        ce_L = F.cross_entropy(logits_L.reshape(-1, self.M), codes_L.reshape(-1))
        return ce_mu + ce_L

    # --- generation --------------------------------------------------------------------------
    @staticmethod
    def _pick(logits: torch.Tensor, greedy: bool, temperature: float, top_k: int | None,
              generator: torch.Generator | None) -> torch.Tensor:
        """(B, M) logits -> (B,) codes: top-1, or a sample at temperature from the top k."""
        if greedy:
            return logits.argmax(dim=-1)
        logits = logits.float() / max(temperature, 1e-8)
        if top_k is not None and top_k < logits.shape[-1]:
            kth = torch.topk(logits, top_k, dim=-1).values[:, -1:]
            logits = logits.masked_fill(logits < kth, float("-inf"))
        probs = F.softmax(logits, dim=-1)
        return torch.multinomial(probs, 1, generator=generator).squeeze(-1)

    def _window(self, mu: torch.Tensor, L: torch.Tensor, onset: torch.Tensor, g: int, known: int,
                end: int, pick, use_cache: bool, ref_e: torch.Tensor, ref) -> None:
        """Fill codes g+known .. end-1 of `mu`, `L` (in place), the codes g .. g+known-1
        being known.  Input position j holds codes g+j-1 (START at j = 0) and onset g+j."""
        inp_mu, inp_L = self.shifted(mu[:, g:end]), self.shifted(L[:, g:end])
        if use_cache:
            cache = KVCache(len(self.blocks))
            if known >= 1:   # the prefix, in one batched call (its logits are known codes)
                x, steps = self._embed(inp_mu[:, :known], inp_L[:, :known], onset[:, g:g + known], 0, ref_e)
                self._run(x, steps, cache)
            for j in range(known, end - g):
                x, steps = self._embed(inp_mu[:, j:j + 1], inp_L[:, j:j + 1], onset[:, g + j:g + j + 1], j, ref_e)
                lm, ll = self._run(x, steps, cache)
                mu[:, g + j], L[:, g + j] = pick(lm[:, -1]), pick(ll[:, -1])
                if j + 1 < end - g:
                    inp_mu[:, j + 1], inp_L[:, j + 1] = mu[:, g + j], L[:, g + j]
        else:            # reference: recompute the whole window at every step
            for j in range(known, end - g):
                lm, ll = self.forward(self.shifted(mu[:, g:g + j + 1]), self.shifted(L[:, g:g + j + 1]),
                                      onset[:, g:g + j + 1], ref)
                mu[:, g + j], L[:, g + j] = pick(lm[:, -1]), pick(ll[:, -1])

    @torch.no_grad()
    def generate(self, onset: torch.Tensor, temperature: float = 1.0,
                 top_k: int | None = None, greedy: bool = True,
                 generator: torch.Generator | None = None, use_cache: bool = True,
                 ref: torch.Tensor | None = None):
        """onset (B, n, onset_dim): the condition of each of the n code steps.  ref
        (B, K, 5): the reference regions (None: the mean reference).
        -> (codes_mu, codes_L), each (B, n) long, in 0..M-1.

        greedy=True takes the most probable code (the paper); greedy=False samples at
        `temperature` from the `top_k` most probable, drawing from `generator` (seeded:
        reproducible).  Runs in eval mode (no dropout) and restores the mode after;
        use_cache=False recomputes every step from scratch (the reference, same result)."""
        if onset.dim() != 3 or onset.shape[2] != self.onset_dim or onset.shape[1] < 1:
            raise ValueError(f"onset must be (B, n >= 1, {self.onset_dim}), got {tuple(onset.shape)}")
        B, n, _ = onset.shape
        dev = onset.device
        onset = onset.to(self.pos_emb.dtype)
        mu = torch.zeros(B, n, dtype=torch.long, device=dev)
        L = torch.zeros(B, n, dtype=torch.long, device=dev)

        def pick(logits):
            return self._pick(logits, greedy, temperature, top_k, generator)
        ref_e = self.ref_embedding(ref, B)

        bs = self.block_size
        hop = max(1, bs // 2)
        was_training = self.training
        self.eval()
        try:
            g, known = 0, 0
            while True:
                end = min(n, g + bs)
                self._window(mu, L, onset, g, known, end, pick, use_cache, ref_e, ref)
                if end == n:
                    break
                g, known = end - (bs - hop), bs - hop
        finally:
            self.train(was_training)
        return mu, L
