"""Co-Speech GPT (main paper section 3.3, supplement B): a cross-conditional GPT in the
style of Bailando that predicts the next d_mu and d_L codes from the previous codes and
the audio onset features.

Sequence of one clip of t steps (stream positions 0..t-1):

    [ audio_0 .. audio_{t-1} | mu_0 .. mu_{t-1} | L_0 .. L_{t-1} ]      (B, 3t, n_embd)

audio = Linear(onset_dim, n_embd) of the onset features pooled to the code rate, mu and
L = nn.Embedding(M, n_embd) of the codes; each stream adds its own slice of one learned
positional embedding (1, 3 * block_size, n_embd).  The attention mask is the 3 x 3
repetition of one lower-triangular t x t matrix: every token of step i attends to the
tokens of all three streams at steps <= i and to nothing later.  Two heads (LayerNorm +
Linear to M): d_mu logits from positions t..2t, d_L logits from 2t..3t; the outputs of
the audio positions are discarded.

Training shift (supplement eq. 3, Bailando): inputs codes[:, :-1], targets codes[:, 1:],
audio condition onset[:, 1:], so the onset of step i+1 stands beside the codes of step
i and the logits at step i predict the codes of step i+1.  A clip of T' = block_size
codes gives block_size - 1 input steps, positions 0 .. block_size - 2.

Generation (`generate`): the first codes are given (the VQ's rest codes, see
VQMotion.rest_codes), then step by step with a KV cache: step i feeds the three tokens
(audio_{i+1}, mu_i, L_i) at stream position i; they attend to the cache and to each
other, so n codes cost n - 1 incremental steps and the result equals recomputing the
whole sequence at every step.  Longer sequences run in overlapping windows of
block_size codes (block_size - 1 input steps, exactly what training sees) with hop
block_size // 2: each new window re-feeds the last block_size - hop generated codes as
its prefix (positions restart at 0; the prefix goes through in one batched forward) and
generates the next hop codes, so the first codes of a window are conditioned on the
previous ones and there is no jump at the joins.  The total cost is linear in n.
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
        self.tok_emb_mu = nn.Embedding(self.M, g.n_embd)
        self.tok_emb_L = nn.Embedding(self.M, g.n_embd)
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

    # --- the transformer over one (part of a) sequence -----------------------------------
    def _embed(self, codes_mu: torch.Tensor, codes_L: torch.Tensor, onset: torch.Tensor,
               start: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Tokens of stream positions start .. start+t-1 -> x (B, 3t, C) in the order
        [audio, mu, L], and the step index of each token (3t,)."""
        t = codes_mu.shape[1]
        bs = self.block_size
        if start + t > bs:
            raise ValueError(f"at most block_size = {bs} steps per window, "
                             f"got positions up to {start + t - 1}")
        pos = torch.arange(start, start + t, device=codes_mu.device)
        a = self.cond_emb(onset) + self.pos_emb[:, pos]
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

    def forward(self, codes_mu: torch.Tensor, codes_L: torch.Tensor, onset: torch.Tensor):
        """codes (B, t) long, onset (B, t, onset_dim) aligned with them (the condition of
        step i+1 beside the codes of step i), t <= block_size.
        -> (logits_mu, logits_L), each (B, t, M); position i predicts the codes of step i+1."""
        B, t = codes_mu.shape
        if codes_L.shape != (B, t) or onset.shape != (B, t, self.onset_dim):
            raise ValueError(f"expected codes (B, t) and onset (B, t, {self.onset_dim}); got "
                             f"{tuple(codes_mu.shape)}, {tuple(codes_L.shape)}, {tuple(onset.shape)}")
        x, steps = self._embed(codes_mu, codes_L, onset, 0)
        return self._run(x, steps)

    def loss(self, codes_mu: torch.Tensor, codes_L: torch.Tensor, onset: torch.Tensor) -> torch.Tensor:
        """Supplement eq. 3 on whole clips: codes (B, T') and onset (B, T', D) of the same
        steps.  Mean over the T' - 1 predicted steps of CE(d_mu) + CE(d_L), so about
        2 log M at initialisation."""
        logits_mu, logits_L = self.forward(codes_mu[:, :-1], codes_L[:, :-1], onset[:, 1:])
        ce_mu = F.cross_entropy(logits_mu.reshape(-1, self.M), codes_mu[:, 1:].reshape(-1))
        ce_L = F.cross_entropy(logits_L.reshape(-1, self.M), codes_L[:, 1:].reshape(-1))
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
                end: int, pick, use_cache: bool) -> None:
        """Fill codes g+known .. end-1 of `mu`, `L` (in place), the codes g .. g+known-1
        being known.  Input position j holds codes g+j and onset g+j+1."""
        if use_cache:
            cache = KVCache(len(self.blocks))
            if known >= 2:   # the prefix except its last code, in one batched call
                x, steps = self._embed(mu[:, g:g + known - 1], L[:, g:g + known - 1],
                                       onset[:, g + 1:g + known], 0)
                self._run(x, steps, cache)
            for j in range(known - 1, end - g - 1):
                x, steps = self._embed(mu[:, g + j:g + j + 1], L[:, g + j:g + j + 1],
                                       onset[:, g + j + 1:g + j + 2], j)
                lm, ll = self._run(x, steps, cache)
                mu[:, g + j + 1], L[:, g + j + 1] = pick(lm[:, -1]), pick(ll[:, -1])
        else:            # reference: recompute the whole window at every step
            for j in range(known - 1, end - g - 1):
                lm, ll = self.forward(mu[:, g:g + j + 1], L[:, g:g + j + 1], onset[:, g + 1:g + j + 2])
                mu[:, g + j + 1], L[:, g + j + 1] = pick(lm[:, -1]), pick(ll[:, -1])

    @torch.no_grad()
    def generate(self, onset: torch.Tensor, first_mu, first_L, temperature: float = 1.0,
                 top_k: int | None = None, greedy: bool = True,
                 generator: torch.Generator | None = None, use_cache: bool = True):
        """onset (B, n, onset_dim): the condition of each of the n code steps (step 0's is
        not used: its codes are given).  first_mu, first_L: int or (B,) long, the codes of
        step 0 (VQMotion.rest_codes()[k][0]).  -> (codes_mu, codes_L), each (B, n) long.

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
        mu[:, 0] = torch.as_tensor(first_mu, dtype=torch.long, device=dev).reshape(-1).expand(B)
        L[:, 0] = torch.as_tensor(first_L, dtype=torch.long, device=dev).reshape(-1).expand(B)

        def pick(logits):
            return self._pick(logits, greedy, temperature, top_k, generator)

        bs = self.block_size
        hop = max(1, bs // 2)
        was_training = self.training
        self.eval()
        try:
            g, known = 0, 1
            while True:
                end = min(n, g + bs)
                self._window(mu, L, onset, g, known, end, pick, use_cache)
                if end == n:
                    break
                g, known = end - (bs - hop), bs - hop
        finally:
            self.train(was_training)
        return mu, L
