"""The KV cache of a packed prefix (architecture.md §8): per-layer keys / values plus what each context sees."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .packing import PackedSequence, PrefixState, extend_prefix_state


@dataclass
class VegaKVCache:
    """Keys / values of a packed prefix, per layer (1, G, P, d) with RoPE applied, plus the
    :class:`PrefixState` (which prefix columns each context sees, next RoPE id per context). Immutable by
    convention: :meth:`extend` returns a new cache."""

    key_values: list[tuple[torch.Tensor, torch.Tensor]]
    state: PrefixState

    @property
    def length(self) -> int:
        return self.state.length

    @property
    def num_contexts(self) -> int:
        return self.state.num_contexts

    def extend(self, chunk_kv: list[tuple[torch.Tensor, torch.Tensor]], chunk: PackedSequence) -> "VegaKVCache":
        """Append a chunk's keys / values; each chunk sequence becomes context ``num_contexts + i``."""
        kv = [(torch.cat([k0, k1], dim=2), torch.cat([v0, v1], dim=2))
              for (k0, v0), (k1, v1) in zip(self.key_values, chunk_kv)]
        return VegaKVCache(kv, extend_prefix_state(self.state, chunk.to(self.state.visible.device)))
