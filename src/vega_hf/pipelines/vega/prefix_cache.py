"""The prefix of a planning call: CFG contexts that share one copy of the history, computed once and cached.

Per scene the prefix packs at most three sequences (architecture.md §5, §8):

    seq "cond"            history (per frame: VAE block, ViT block [, past action]) + instruction
    seq "no_image"        the same with the history images dropped (their RoPE ids still advance) + instruction
    seq "no_past_action"  the history with its past-action blocks dropped (RoPE ids still advance) + instruction

and the CFG contexts are rows of the :class:`~vega_hf.models.vega.packing.PrefixState` over those columns:

    cond            every column of seq "cond"
    no_text         seq "cond" without its instruction columns; next RoPE id = the instruction's first id (a
                    dropped text block does not advance the counter)
    no_image        every column of seq "no_image"
    no_past_action  every column of seq "no_past_action" (action guidance, ``config.past_actions_droppable``)

A call without past actions (``config.past_actions_droppable``) drops them in every sequence: its cond context
is the training sample whose past actions were dropped, token for token, and there is no no-past-action context.

This is exact: the history blocks never attend to the instruction (block lower-triangular mask), so their
keys / values are the same in the cond and the no-text context, and both contexts read one copy. Each
history frame therefore goes through the ViT and the decoder once per call, whatever the number of CFG
contexts or trajectories.

Scenes are prefilled one at a time (attention cost linear in the batch) and their caches concatenated along
the key axis with a block-diagonal visibility, so each denoising step still runs every scene, context and
trajectory in one forward. :class:`RecomputeEvaluator` is the no-cache reference: the same sequences, but
every token recomputed at every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ...models.vega.kv_cache import VegaKVCache
from ...models.vega.packing import Block, PackedSequence, PrefixState, extend_prefix_state, join, pack
from ...models.vega.sequence import history_blocks, prompt_block

CONTEXTS = ("cond", "no_text", "no_image", "no_past_action")


@dataclass
class ContextTable:
    """``names``: contexts present (a subset of :data:`CONTEXTS`, in that order); ``index[b][name]``: the
    context id of scene b's context in the prefix state."""

    names: tuple[str, ...]
    index: list[dict[str, int]]

    def ids(self, names=None) -> list[int]:
        """Context ids scene-major, then in ``names`` order (default: all present)."""
        names = self.names if names is None else names
        return [row[n] for row in self.index for n in names]


def scene_sequences(config, tokenizer, *, latents, pixels, instruction, past_actions, future_index,
                    no_image: bool, no_past_action: bool = False) -> tuple[list[list[Block]], bool]:
    """Prefix sequences of one scene (cond, then no_image and no_past_action when asked for) and whether the
    instruction was truncated.

    Args:
        latents: (K, C, h, w) VAE latents; pixels: (K, 3, H, W) ViT pixels in [-1, 1];
        past_actions: (K-1, A) normalised deltas or None (interleaved history: every sequence then drops
            its past-action blocks; ``config.past_actions_droppable`` is checked by the pipeline's inputs).
    """
    text, truncated = prompt_block(config, tokenizer, instruction, future_index)
    drop_past = config.history_actions == "interleave" and past_actions is None
    if no_past_action and drop_past:
        raise ValueError("a no-past-action context needs past actions to leave out")

    def history(**drop):
        return history_blocks(config, latents, pixels, past_actions, **{"drop_past_actions": drop_past, **drop})

    seqs = [history() + [text]]
    if no_image:
        seqs.append(history(drop_vision=True) + [text])
    if no_past_action:
        seqs.append(history(drop_past_actions=True) + [text])
    return seqs, truncated


def context_state(prefix: PackedSequence, names, scene_first_seq: list[int]) -> PrefixState:
    """Rows of the CFG contexts over an (uncached) packed prefix whose scene b starts at sequence
    ``scene_first_seq[b]`` with its "cond" sequence, followed by its "no_image" and "no_past_action" ones
    when those contexts are in ``names`` (the order of :func:`scene_sequences`)."""
    base = prefix.prefix_state()
    own_seq = [n for n in ("no_image", "no_past_action") if n in names]  # contexts with a sequence of their own
    rows, nxt = [], []
    for first in scene_first_seq:
        for name in names:
            if name == "cond":
                rows.append(base.visible[first]), nxt.append(base.next_position[first])
            elif name == "no_text":
                (text,) = [s for s in prefix.blocks if s.sequence == first and s.kind == "text"]
                row = base.visible[first].clone()
                row[text.start:text.stop] = False
                rows.append(row), nxt.append(torch.as_tensor(text.position))
            else:
                seq = first + 1 + own_seq.index(name)
                rows.append(base.visible[seq]), nxt.append(base.next_position[seq])
    return PrefixState(visible=torch.stack(rows), next_position=torch.stack(nxt).long())


def merge_caches(caches: list[VegaKVCache]) -> VegaKVCache:
    """Concatenate independent prefix caches along the key axis; context c of cache i sees only cache i's
    columns and keeps its RoPE state. Context ids follow cache order."""
    if len(caches) == 1:
        return caches[0]
    kv = [tuple(torch.cat([c.key_values[i][j] for c in caches], dim=2) for j in (0, 1))
          for i in range(len(caches[0].key_values))]
    total = sum(c.length for c in caches)
    rows, col = [], 0
    for c in caches:
        vis = c.state.visible.new_zeros(c.num_contexts, total)
        vis[:, col:col + c.length] = c.state.visible
        rows.append(vis)
        col += c.length
    state = PrefixState(visible=torch.cat(rows), next_position=torch.cat([c.state.next_position for c in caches]))
    return VegaKVCache(kv, state)


@dataclass
class Velocities:
    """Velocities of a chunk's noisy tokens: actions (S_act, T, A), image tokens (N_vae, D_lat); float32."""

    action: torch.Tensor | None
    image: torch.Tensor | None


class CachedEvaluator:
    """Runs chunks against a fixed :class:`VegaKVCache` (only the chunk's tokens are computed)."""

    def __init__(self, model, cache: VegaKVCache):
        self.model, self.cache = model, cache
        self.layout = None  # of the last chunk: every denoising step has the same layout, only new values

    @property
    def state(self) -> PrefixState:
        return self.cache.state

    def velocities(self, chunk: PackedSequence) -> Velocities:
        if self.layout is None or not self.layout.matches(chunk, self.cache.length):
            self.layout = self.model.sequence_layout(chunk, self.cache.length)
        out = self.model.forward_chunk(chunk, self.cache, layout=self.layout)
        return Velocities(out.action_velocity, out.image_velocity)

    def extend(self, chunk: PackedSequence) -> "CachedEvaluator":
        """Append a clean chunk (e.g. the planned actions); its sequences become new contexts."""
        return CachedEvaluator(self.model, self.model.forward_chunk(chunk, self.cache, return_cache=True).cache)


class RecomputeEvaluator:
    """No-cache reference: every call recomputes the whole sequence [prefix | chunk] (ViT included)."""

    def __init__(self, model, prefix: PackedSequence, state: PrefixState):
        self.model, self.prefix, self.state = model, prefix, state

    def velocities(self, chunk: PackedSequence) -> Velocities:
        full = join(self.prefix, chunk)
        act, img = self.model.predictions(self.model.forward_packed(full), full)
        return Velocities(full.noisy_action_blocks(act) if act.numel() else None, img if img.numel() else None)

    def extend(self, chunk: PackedSequence) -> "RecomputeEvaluator":
        return RecomputeEvaluator(self.model, join(self.prefix, chunk), extend_prefix_state(self.state, chunk))


def build_prefix(model, scenes: list[list[list[Block]]], names, use_cache: bool = True):
    """Prefill the prefix sequences of every scene. Returns (evaluator, :class:`ContextTable`).

    Args:
        scenes: per scene its sequences from :func:`scene_sequences`.
        names: the contexts to expose (subset of :data:`CONTEXTS`; "no_image" / "no_past_action" need their
            sequences from :func:`scene_sequences`).
        use_cache: False returns the :class:`RecomputeEvaluator` reference instead.
    """
    names = tuple(n for n in CONTEXTS if n in names)
    per_scene = len(names)
    table = ContextTable(names, [{n: b * per_scene + j for j, n in enumerate(names)} for b in range(len(scenes))])
    config = model.config
    if not use_cache:
        prefix = pack([seq for seqs in scenes for seq in seqs], config)
        firsts, start = [], 0
        for seqs in scenes:
            firsts.append(start)
            start += len(seqs)
        return RecomputeEvaluator(model, prefix, context_state(prefix, names, firsts)), table
    caches = []
    for seqs in scenes:
        prefix = pack(seqs, config)
        cache = model.build_cache(prefix)
        caches.append(VegaKVCache(cache.key_values, context_state(prefix, names, [0])))
    return CachedEvaluator(model, merge_caches(caches)), table
