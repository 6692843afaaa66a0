"""Mixture-of-Transformers decoder layer: one full weight set per expert, ONE joint attention over all tokens.

Legend: L tokens of the chunk, P cached prefix tokens, N_e tokens of expert e, D_e its width, H query heads,
G key/value heads, d head_dim. Each expert's tokens live at the expert's own width D_e (und/gen 3584 and act
256 in the 7B): the expert projects its own group of tokens to q (N_e, H, d) / k, v (N_e, G, d), the groups are
scattered into sequence order for one attention over (P + L) keys, and the output rows are gathered back per
expert for its o-projection and MLP. Nothing is zero-padded to a common width.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import torch
from torch import nn
from transformers.modeling_layers import GradientCheckpointingLayer
from transformers.modeling_utils import ALL_ATTENTION_FUNCTIONS
from transformers.models.qwen2.modeling_qwen2 import Qwen2MLP, Qwen2RMSNorm, apply_rotary_pos_emb, repeat_kv

from .configuration_vega import EXPERT_NAMES, VegaConfig


def eager_attention_forward(module: nn.Module, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
                            attention_mask: torch.Tensor | None, scaling: float, dropout: float = 0.0, **kwargs):
    """Reference attention. query (B, H, Lq, d), key / value (B, G, Lk, d), mask (B, 1, Lq, Lk) bool
    (True = attend) or additive float. Returns ((B, Lq, H, d), probabilities (B, H, Lq, Lk))."""
    key = repeat_kv(key, module.num_key_value_groups)
    value = repeat_kv(value, module.num_key_value_groups)
    scores = torch.matmul(query, key.transpose(2, 3)) * scaling
    if attention_mask is not None:
        if attention_mask.dtype == torch.bool:
            scores = scores.masked_fill(~attention_mask, torch.finfo(scores.dtype).min)
        else:
            scores = scores + attention_mask
    probs = torch.softmax(scores, dim=-1, dtype=torch.float32).to(query.dtype)
    probs = nn.functional.dropout(probs, p=dropout, training=module.training)
    return torch.matmul(probs, value).transpose(1, 2).contiguous(), probs


@dataclass
class ExpertRouting:
    """Which chunk tokens each expert owns.

    ``names``: experts of the model (order of the per-expert hidden tuple); ``index[e]``: (N_e,) ascending
    chunk positions of expert e; ``inverse``: (L,) so that ``cat(per_expert)[inverse]`` is in sequence order;
    ``row``: (L,) row of each chunk token inside its expert's tensor.
    """

    names: tuple[str, ...]
    index: list[torch.Tensor]
    inverse: torch.Tensor
    row: torch.Tensor

    @classmethod
    def from_expert_ids(cls, expert_ids: torch.Tensor, names: tuple[str, ...]) -> "ExpertRouting":
        index = [torch.nonzero(expert_ids == EXPERT_NAMES.index(n)).squeeze(1) for n in names]
        routed = sum(len(i) for i in index)
        if routed != len(expert_ids):
            raise ValueError(f"{len(expert_ids) - routed} tokens are routed to an expert this model does not have "
                             f"(model experts: {list(names)})")
        perm = torch.cat(index)
        row = torch.empty_like(expert_ids)
        for idx in index:
            row[idx] = torch.arange(len(idx), device=expert_ids.device)
        return cls(names=names, index=index, inverse=torch.argsort(perm), row=row)


@dataclass
class GroupedMask:
    """A chunk-vs-cache mask split by what the rows see, so attention skips the columns a group never sees.

    A chunk run against a cache (denoising steps) usually mixes contexts that see very different parts of the
    prefix (the no-image context sees only the instruction). ``groups`` holds, per group of chunk rows that share
    one prefix visibility pattern, ``(rows (n,), cols (m,), mask (1, 1, n, m))``: attention of those rows over
    just their visible columns. Exactly equal to the dense masked attention (masked columns have zero weight).
    """

    groups: list[tuple[torch.Tensor, torch.Tensor | slice, torch.Tensor]]

    @classmethod
    def from_dense(cls, mask: torch.Tensor, prefix_length: int, min_saving: float = 0.25) -> "GroupedMask | None":
        """(L, P + L) bool -> GroupedMask, or None when grouping would save < ``min_saving`` of the work."""
        patterns, group_of = torch.unique(mask[:, :prefix_length], dim=0, return_inverse=True)
        groups, work = [], 0
        for g in range(len(patterns)):
            rows = torch.nonzero(group_of == g).squeeze(1)
            cols = torch.nonzero(mask[rows].any(0)).squeeze(1)
            lo, hi = int(cols[0]), int(cols[-1]) + 1
            if hi - lo <= 1.25 * len(cols):  # nearly contiguous: a slice is a view, no gather per layer
                cols = slice(lo, hi)
            sub = mask[rows][:, cols]
            groups.append((rows, cols, sub[None, None]))
            work += sub.numel()
        if work > (1.0 - min_saving) * mask.numel():
            return None
        return cls(groups)


class VegaExpertBlock(nn.Module):
    """One expert's weights in one decoder layer (Qwen2 layout + per-head q/k RMSNorm before RoPE)."""

    def __init__(self, config: VegaConfig, expert: str):
        super().__init__()
        width = config.expert_config(expert).hidden_size
        heads, kv_heads, d = config.num_attention_heads, config.num_key_value_heads, config.head_dim
        self.input_layernorm = Qwen2RMSNorm(width, eps=config.rms_norm_eps)
        self.q_proj = nn.Linear(width, heads * d, bias=True)
        self.k_proj = nn.Linear(width, kv_heads * d, bias=True)
        self.v_proj = nn.Linear(width, kv_heads * d, bias=True)
        self.o_proj = nn.Linear(heads * d, width, bias=False)
        self.q_norm = Qwen2RMSNorm(d, eps=config.rms_norm_eps) if config.qk_norm else nn.Identity()
        self.k_norm = Qwen2RMSNorm(d, eps=config.rms_norm_eps) if config.qk_norm else nn.Identity()
        self.post_attention_layernorm = Qwen2RMSNorm(width, eps=config.rms_norm_eps)
        mlp_config = SimpleNamespace(hidden_size=width, hidden_act=config.hidden_act,
                                     intermediate_size=config.expert_config(expert).intermediate_size)
        self.mlp = Qwen2MLP(mlp_config)

    def qkv(self, hidden: torch.Tensor, heads: int, kv_heads: int, d: int):
        """(N, D) -> q (N, H, d), k (N, G, d), v (N, G, d); q and k RMS-normed per head."""
        x = self.input_layernorm(hidden)
        q = self.q_norm(self.q_proj(x).view(-1, heads, d))
        k = self.k_norm(self.k_proj(x).view(-1, kv_heads, d))
        return q, k, self.v_proj(x).view(-1, kv_heads, d)

    def finish(self, hidden: torch.Tensor, attn: torch.Tensor) -> torch.Tensor:
        """Residual o-projection then residual SwiGLU MLP: (N, D), (N, H * d) -> (N, D)."""
        hidden = hidden + self.o_proj(attn)
        return hidden + self.mlp(self.post_attention_layernorm(hidden))


class VegaJointAttention(nn.Module):
    """Parameter-free: dispatches one attention over all experts' tokens via transformers' interface."""

    def __init__(self, config: VegaConfig, layer_idx: int):
        super().__init__()
        self.config, self.layer_idx = config, layer_idx
        self.num_key_value_groups = config.num_attention_heads // config.num_key_value_heads
        self.scaling = config.head_dim**-0.5
        self.is_causal = False  # the mask is always explicit

    def forward(self, query, key, value, attention_mask):
        fn = ALL_ATTENTION_FUNCTIONS.get_interface(self.config._attn_implementation, eager_attention_forward)
        dropout = self.config.attention_dropout if self.training else 0.0
        out, _ = fn(self, query, key, value, attention_mask, scaling=self.scaling, dropout=dropout)
        return out


class VegaDecoderLayer(GradientCheckpointingLayer):
    """Per-expert projections -> joint attention -> per-expert o-projection + MLP."""

    # The layer only reads the (fixed) prefix cache, so a checkpointed recompute sees the same states.
    _can_checkpoint_with_cache = True

    def __init__(self, config: VegaConfig, layer_idx: int):
        super().__init__()
        self.config = config
        self.experts = nn.ModuleDict({name: VegaExpertBlock(config, name) for name in config.expert_names})
        self.self_attn = VegaJointAttention(config, layer_idx)

    def forward(self, *hidden: torch.Tensor, routing: ExpertRouting, position_embeddings, attention_mask,
                prefix_kv: tuple[torch.Tensor, torch.Tensor] | None = None, return_kv: bool = False):
        """
        Args:
            hidden: one (N_e, D_e) tensor per expert, in ``routing.names`` order.
            position_embeddings: RoPE (cos, sin), each (1, L, d).
            attention_mask: the backend's mask over (L, P + L) (bool (1, 1, L, P + L), a flex BlockMask, or a
                :class:`GroupedMask` for a chunk run against a cache).
            prefix_kv: cached (key, value) of P prefix tokens, each (1, G, P, d), RoPE applied; not modified.
        Returns:
            the per-expert hidden states, plus this chunk's (key, value) (1, G, L, d) when ``return_kv``.
        """
        c = self.config
        heads, kv_heads, d = c.num_attention_heads, c.num_key_value_heads, c.head_dim
        # At inference an expert without tokens in this chunk (e.g. und and gen during action denoising) is
        # skipped. With grads on it still runs on its empty group, so DDP sees every parameter used.
        active = [h.shape[0] > 0 or torch.is_grad_enabled() for h in hidden]
        parts = [self.experts[n].qkv(h, heads, kv_heads, d)
                 for n, h, a in zip(routing.names, hidden, active) if a]
        # Scatter the expert groups into sequence order: (L, heads, d) -> (1, heads, L, d). Skipped groups are
        # empty, so dropping them from the concatenation leaves routing.inverse valid.
        q, k, v = (torch.cat([p[i] for p in parts])[routing.inverse].transpose(0, 1)[None] for i in range(3))
        cos, sin = position_embeddings
        q, k = apply_rotary_pos_emb(q, k, cos, sin)
        new_kv = (k, v)
        if prefix_kv is not None:
            k, v = torch.cat([prefix_kv[0], k], dim=2), torch.cat([prefix_kv[1], v], dim=2)
        if isinstance(attention_mask, GroupedMask):
            attn = q.new_empty(q.shape[2], heads * d)
            for rows, cols, m in attention_mask.groups:
                out = self.self_attn(q[:, :, rows], k[:, :, cols], v[:, :, cols], m)[0]
                attn[rows] = out.reshape(len(rows), heads * d)
        else:
            attn = self.self_attn(q, k, v, attention_mask)[0].reshape(q.shape[2], heads * d)  # (L, H * d)
        out = tuple(self.experts[n].finish(h, attn[idx]) if a else h
                    for n, h, idx, a in zip(routing.names, hidden, routing.index, active))
        return (*out, new_kv) if return_kv else out
