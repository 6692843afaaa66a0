"""Packed-sequence data structures and the packer. The layout, its rules and a worked example are documented
in :mod:`vega_hf.models.vega.sequence` (the public import point for everything here)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import torch

from .configuration_vega import EXPERT_NAMES, VegaConfig
from .image_processing import grid_position_ids, patchify, unpatchify

BLOCK_KINDS = ("text", "vit", "vae", "action")
UND, GEN = EXPERT_NAMES.index("und"), EXPERT_NAMES.index("gen")


@dataclass
class Block:
    """One block of a sequence plan.

    ``data`` by kind: text -> list of token ids (markers included); vit -> (3, H, W) pixels in [-1, 1];
    vae -> (C, h, w) VAE latent (already scaled / shifted); action -> (n, A) normalised actions.
    ``noisy`` marks a denoising target (loss block in training; its ``data`` is x0 there and x_t at inference,
    with ``timestep`` t). ``dropped`` removes the tokens but keeps the RoPE rule (condition dropout).
    """

    kind: str
    data: object
    noisy: bool = False
    timestep: float = 0.0
    dropped: bool = False
    name: str = ""

    def __post_init__(self):
        if self.kind not in BLOCK_KINDS:
            raise ValueError(f"Block.kind must be one of {list(BLOCK_KINDS)}, got {self.kind!r}")
        if self.noisy and self.kind in ("text", "vit"):
            raise ValueError(f"only vae and action blocks can be noisy, got a noisy {self.kind} block")


@dataclass
class BlockSpan:
    """Where a packed block sits: sequence index, token range [start, stop) in the chunk, RoPE id."""

    sequence: int
    kind: str
    name: str
    start: int
    stop: int
    position: int
    noisy: bool


@dataclass
class PrefixState:
    """What continuations of a cached prefix may see: ``visible`` (C, P) bool (context c may attend to prefix
    column j) and ``next_position`` (C,) RoPE id of the next block of each context."""

    visible: torch.Tensor
    next_position: torch.Tensor

    @property
    def num_contexts(self) -> int:
        return self.visible.shape[0]

    @property
    def length(self) -> int:
        return self.visible.shape[1]


@dataclass
class PackedSequence:
    """A packed chunk of tokens (axes and rules: :mod:`vega_hf.models.vega.sequence`). All tensors on one device
    (:func:`pack` builds on the CPU; ``.to(device)`` moves it; the model moves it to its device if needed).

    Per token (L): ``expert_ids`` (index into ``EXPERT_NAMES``), ``position_ids`` (RoPE), ``sample_ids``
    (sequence index), ``token_noisy``. ``attention_mask`` (L, P + L) bool, True = may attend; the first P
    columns are the cached prefix (``prefix_length`` = P).
    Inputs by path, each with ``*_index`` = token positions in the chunk:
      text: ``text_ids`` (N_txt,);
      ViT: ``vit_patches`` (N_vit, D_vit), ``vit_position_ids`` (crop ids), ``vit_grid`` (n_images, 2);
      VAE: ``vae_tokens`` (N_vae, D_lat), ``vae_position_ids``, ``vae_timesteps``, ``vae_noisy``,
        ``vae_block`` (N_vae,) block number, ``vae_grid`` (B_vae, 2) latent-token grid of each block;
      actions: ``action_tokens`` (N_act, A), ``action_position_ids`` (step index), ``action_timesteps``,
        ``action_noisy``, ``action_block`` (N_act,).
    For noisy blocks the values are x0 (training targets; the model adds noise) or x_t (inference).
    Per sequence (S): ``sequence_context`` (parent prefix context, -1 if none), ``next_position``.
    """

    attention_mask: torch.Tensor
    expert_ids: torch.Tensor
    position_ids: torch.Tensor
    sample_ids: torch.Tensor
    token_noisy: torch.Tensor
    text_ids: torch.Tensor
    text_index: torch.Tensor
    vit_patches: torch.Tensor
    vit_index: torch.Tensor
    vit_position_ids: torch.Tensor
    vit_grid: torch.Tensor
    vae_tokens: torch.Tensor
    vae_index: torch.Tensor
    vae_position_ids: torch.Tensor
    vae_timesteps: torch.Tensor
    vae_noisy: torch.Tensor
    vae_block: torch.Tensor
    vae_grid: torch.Tensor
    action_tokens: torch.Tensor
    action_index: torch.Tensor
    action_position_ids: torch.Tensor
    action_timesteps: torch.Tensor
    action_noisy: torch.Tensor
    action_block: torch.Tensor
    sequence_context: torch.Tensor
    next_position: torch.Tensor
    prefix_length: int = 0
    blocks: list = field(default_factory=list)

    @property
    def length(self) -> int:
        return self.expert_ids.shape[0]

    @property
    def num_sequences(self) -> int:
        return self.next_position.shape[0]

    def to(self, device=None, dtype=None) -> "PackedSequence":
        """Move tensors to ``device``; ``dtype`` casts only the float inputs."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor):
                v = v.to(device=device, dtype=dtype if (dtype is not None and v.is_floating_point()) else None)
            out[f.name] = v
        return PackedSequence(**out)

    def replace(self, **changes) -> "PackedSequence":
        return replace(self, **changes)

    def prefix_state(self) -> PrefixState:
        """Visibility / RoPE state for continuations of this (uncached) sequence used as a cache prefix."""
        if self.prefix_length:
            raise ValueError("prefix_state() needs an uncached sequence; extend a cache with extend_prefix_state")
        return PrefixState(visible=_own_visibility(self), next_position=self.next_position.clone())

    def with_noisy_actions(self, x_t: torch.Tensor, t) -> "PackedSequence":
        """Copy with new values (B, T, A) and noise levels (scalar or (B,)) for the noisy action blocks, in
        packing order: the next denoising step without re-packing."""
        noisy = self.action_noisy
        tokens, steps = self.action_tokens.clone(), self.action_timesteps.clone()
        tokens[noisy] = x_t.reshape(-1, tokens.shape[1]).to(tokens)
        per_block = torch.as_tensor(t, dtype=steps.dtype, device=steps.device).expand(x_t.shape[0])  # (B,)
        steps[noisy] = per_block.repeat_interleave(x_t.shape[1])
        return replace(self, action_tokens=tokens, action_timesteps=steps)

    def with_noisy_latents(self, tokens: torch.Tensor, t) -> "PackedSequence":
        """Copy with new values (N_vae_noisy, D_lat) and noise level (scalar or per token) for the noisy VAE
        tokens (patchified, packing order)."""
        noisy = self.vae_noisy
        values, steps = self.vae_tokens.clone(), self.vae_timesteps.clone()
        values[noisy] = tokens.to(values)
        steps[noisy] = torch.as_tensor(t, dtype=steps.dtype, device=steps.device)
        return replace(self, vae_tokens=values, vae_timesteps=steps)

    def noisy_action_blocks(self, values: torch.Tensor) -> torch.Tensor:
        """(N_noisy_act, A) per-token values of the noisy action tokens (sequence order) -> (B, T, A)."""
        counts = torch.bincount(self.action_block[self.action_noisy]).tolist()
        counts = [c for c in counts if c]
        if len(set(counts)) > 1:
            raise ValueError(f"noisy action blocks have different lengths {counts}")
        return values.reshape(len(counts), counts[0] if counts else 0, values.shape[-1])

    def noisy_latents(self, values: torch.Tensor, config: VegaConfig) -> list[torch.Tensor]:
        """(N_noisy_vae, D_lat) per-token values of the noisy VAE tokens -> one (C, h, w) latent per block."""
        out, start = [], 0
        for b in torch.unique(self.vae_block[self.vae_noisy]).tolist():
            grid = tuple(self.vae_grid[b].tolist())
            n = grid[0] * grid[1]
            out.append(unpatchify(values[start:start + n], grid, config.latent_patch_size, config.latent_channels))
            start += n
        return out


def extend_prefix_state(state: PrefixState, chunk: PackedSequence) -> PrefixState:
    """Prefix state after appending ``chunk`` (packed as continuations of ``state``) to the cache.

    The old contexts keep their rows (they do not see the new columns); each chunk sequence becomes a new
    context, numbered ``state.num_contexts + i``, that sees its parent's prefix columns and its own
    non-noisy chunk tokens.
    """
    if chunk.prefix_length != state.length:
        raise ValueError(f"chunk was packed against a prefix of {chunk.prefix_length} tokens, state has {state.length}")
    new_rows = torch.cat([state.visible[chunk.sequence_context], _own_visibility(chunk)], dim=1)
    old_rows = torch.cat([state.visible, state.visible.new_zeros(state.num_contexts, chunk.length)], dim=1)
    return PrefixState(visible=torch.cat([old_rows, new_rows]),
                       next_position=torch.cat([state.next_position, chunk.next_position]))


def _own_visibility(chunk: PackedSequence) -> torch.Tensor:
    """(S, L): sequence s may see its own non-noisy tokens of ``chunk``."""
    seqs = torch.arange(chunk.num_sequences, device=chunk.sample_ids.device)
    return (chunk.sample_ids[None, :] == seqs[:, None]) & ~chunk.token_noisy[None, :]


# -------------------------------------------------------------------------------------------------- packing


class _Builder:
    """Accumulates tokens of all sequences; each list entry is one token or one input row."""

    def __init__(self, config: VegaConfig):
        self.config = config
        self.planner = EXPERT_NAMES.index(config.planner_expert)
        # Expert of <|action_start|> / <|action_end|>: und (the release: markers are text tokens, in training,
        # inference and interleaved past actions alike), or the planner (action_marker_expert="act", vega-hf 0.1).
        self.action_marker = self.planner if config.action_marker_expert == "act" else UND
        self.expert, self.pos, self.seq, self.noisy = [], [], [], []
        self.text_ids, self.text_index = [], []
        self.vit = {"patches": [], "index": [], "pos": [], "grid": []}
        self.vae = {"tokens": [], "index": [], "pos": [], "t": [], "noisy": [], "block": [], "grid": []}
        self.act = {"tokens": [], "index": [], "pos": [], "t": [], "noisy": [], "block": []}
        self.spans: list[BlockSpan] = []

    @property
    def cursor(self) -> int:
        return len(self.expert)

    def _token(self, expert: int, pos: int, seq: int, noisy: bool) -> int:
        self.expert.append(expert), self.pos.append(pos), self.seq.append(seq), self.noisy.append(noisy)
        return self.cursor - 1

    def _marker(self, token_id: int, expert: int, pos: int, seq: int, noisy: bool) -> None:
        self.text_index.append(self._token(expert, pos, seq, noisy))
        self.text_ids.append(token_id)

    def add(self, block: Block, seq: int, pos: int) -> None:
        c, start, n = self.config, self.cursor, block.noisy
        if block.kind == "text":
            for i, tid in enumerate(block.data):
                self._marker(int(tid), UND, pos + i, seq, False)
        elif block.kind == "vit":
            patches, grid = patchify(torch.as_tensor(block.data, dtype=torch.float32), c.vision_config.patch_size)
            self._marker(c.vision_start_token_id, UND, pos, seq, n)
            self.vit["index"].append(torch.arange(self.cursor, self.cursor + len(patches)))
            for _ in range(len(patches)):
                self._token(UND, pos, seq, n)
            self.vit["patches"].append(patches)
            self.vit["pos"].append(grid_position_ids(grid, c.vit_max_patches_per_side))
            self.vit["grid"].append(grid)
            self._marker(c.vision_end_token_id, UND, pos, seq, n)
        elif block.kind == "vae":
            latent = torch.as_tensor(block.data, dtype=torch.float32)
            if latent.ndim != 3 or latent.shape[0] != c.latent_channels:
                raise ValueError(f"VAE latent must be ({c.latent_channels}, h, w), got {tuple(latent.shape)}")
            tokens, grid = patchify(latent, c.latent_patch_size)
            self._marker(c.vision_start_token_id, UND, pos, seq, n)
            self.vae["index"].append(torch.arange(self.cursor, self.cursor + len(tokens)))
            for _ in range(len(tokens)):
                self._token(GEN, pos, seq, n)
            self._fill(self.vae, tokens, block, grid_position_ids(grid, c.max_latent_size))
            self.vae["grid"].append(grid)
            self._marker(c.vision_end_token_id, UND, pos, seq, n)
        else:
            actions = torch.as_tensor(block.data, dtype=torch.float32)
            if actions.ndim != 2 or actions.shape[1] != c.action_dim or not 1 <= len(actions) <= c.max_action_positions:
                raise ValueError(f"action block must be (1 <= n <= {c.max_action_positions}, {c.action_dim}), "
                                 f"got {tuple(actions.shape)}")
            self._marker(c.action_start_token_id, self.action_marker, pos, seq, n)
            self.act["index"].append(torch.arange(self.cursor, self.cursor + len(actions)))
            for _ in range(len(actions)):
                self._token(self.planner, pos, seq, n)
            self._fill(self.act, actions, block, torch.arange(len(actions)))
            self._marker(c.action_end_token_id, self.action_marker, pos, seq, n)
        self.spans.append(BlockSpan(seq, block.kind, block.name, start, self.cursor, pos, n))

    @staticmethod
    def _fill(store: dict, values: torch.Tensor, block: Block, positions: torch.Tensor) -> None:
        k = len(values)
        store["tokens"].append(values)
        store["pos"].append(positions)
        store["t"].append(torch.full((k,), float(block.timestep) if block.noisy else 0.0))
        store["noisy"].append(torch.full((k,), block.noisy, dtype=torch.bool))
        store["block"].append(torch.full((k,), len(store["block"]), dtype=torch.long))


def _cat(parts: list, empty_shape: tuple, dtype=torch.float32) -> torch.Tensor:
    return torch.cat(parts) if parts else torch.zeros(empty_shape, dtype=dtype)


def _sequence_mask(spans: list[BlockSpan], length: int) -> torch.Tensor:
    """(L, L) mask of the rules in the module docstring (spans of all sequences, in packing order)."""
    mask = torch.zeros(length, length, dtype=torch.bool)
    for i, b in enumerate(spans):
        if b.kind == "text":
            mask[b.start:b.stop, b.start:b.stop] = torch.ones(b.stop - b.start, b.stop - b.start).tril().bool()
        else:
            mask[b.start:b.stop, b.start:b.stop] = True
        for earlier in spans[:i]:
            if earlier.sequence == b.sequence and not earlier.noisy:
                mask[b.start:b.stop, earlier.start:earlier.stop] = True
    return mask


def pack(sequences: list[list[Block]], config: VegaConfig, prefix: PrefixState | None = None,
         contexts: list[int] | None = None) -> PackedSequence:
    """Pack sequences of blocks into one :class:`PackedSequence` (rules in the module docstring).

    Args:
        sequences: S lists of blocks (samples, CFG contexts, or continuations of ``prefix`` contexts).
        prefix: state of a cached prefix (:meth:`PackedSequence.prefix_state`); then ``contexts[i]`` is the
            prefix context sequence i continues, its RoPE counter starts at that context's next id, and the
            mask gets the P prefix columns first.
    """
    if not sequences:
        raise ValueError("pack() needs at least one sequence")
    if (prefix is None) != (contexts is None) or (contexts is not None and len(contexts) != len(sequences)):
        raise ValueError("pass prefix and contexts together, one context index per sequence")
    b = _Builder(config)
    next_pos = []
    for s, blocks in enumerate(sequences):
        pos = 0 if prefix is None else int(prefix.next_position[contexts[s]])
        for block in blocks:
            if not isinstance(block, Block):
                raise ValueError(f"sequence {s} holds a {type(block).__name__}, expected Block")
            if not block.dropped:
                b.add(block, s, pos)
            if block.kind == "text":
                pos += 0 if block.dropped else len(block.data)
            elif not block.noisy:
                pos += 1
        next_pos.append(pos)
    length = b.cursor
    own = _sequence_mask(b.spans, length)
    seq_ids = torch.tensor(b.seq, dtype=torch.long)
    if prefix is None:
        mask, ctx = own, torch.full((len(sequences),), -1, dtype=torch.long)
    else:
        ctx = torch.tensor(contexts, dtype=torch.long)
        mask = torch.cat([prefix.visible.cpu()[ctx[seq_ids]], own], dim=1)
    c = config
    return PackedSequence(
        attention_mask=mask, expert_ids=torch.tensor(b.expert, dtype=torch.long),
        position_ids=torch.tensor(b.pos, dtype=torch.long), sample_ids=seq_ids,
        token_noisy=torch.tensor(b.noisy, dtype=torch.bool),
        text_ids=torch.tensor(b.text_ids, dtype=torch.long), text_index=torch.tensor(b.text_index, dtype=torch.long),
        vit_patches=_cat(b.vit["patches"], (0, 3 * c.vision_config.patch_size**2)),
        vit_index=_cat(b.vit["index"], (0,), torch.long), vit_position_ids=_cat(b.vit["pos"], (0,), torch.long),
        vit_grid=torch.tensor(b.vit["grid"], dtype=torch.long).reshape(-1, 2),
        vae_tokens=_cat(b.vae["tokens"], (0, c.latent_token_dim)), vae_index=_cat(b.vae["index"], (0,), torch.long),
        vae_position_ids=_cat(b.vae["pos"], (0,), torch.long), vae_timesteps=_cat(b.vae["t"], (0,)),
        vae_noisy=_cat(b.vae["noisy"], (0,), torch.bool), vae_block=_cat(b.vae["block"], (0,), torch.long),
        vae_grid=torch.tensor(b.vae["grid"], dtype=torch.long).reshape(-1, 2),
        action_tokens=_cat(b.act["tokens"], (0, c.action_dim)), action_index=_cat(b.act["index"], (0,), torch.long),
        action_position_ids=_cat(b.act["pos"], (0,), torch.long), action_timesteps=_cat(b.act["t"], (0,)),
        action_noisy=_cat(b.act["noisy"], (0,), torch.bool), action_block=_cat(b.act["block"], (0,), torch.long),
        sequence_context=ctx, next_position=torch.tensor(next_pos, dtype=torch.long),
        prefix_length=0 if prefix is None else prefix.length, blocks=b.spans,
    )


def join(prefix: PackedSequence, chunk: PackedSequence) -> PackedSequence:
    """The uncached equivalent of ``chunk`` run against the cache of ``prefix``: one sequence
    [prefix | chunk] with mask [[prefix mask, 0], [chunk mask]]. Chunk sequences get ids S_prefix + i."""
    if prefix.prefix_length or chunk.prefix_length != prefix.length:
        raise ValueError("join() needs an uncached prefix and a chunk packed against it")
    p, s = prefix.length, prefix.num_sequences
    top = torch.cat([prefix.attention_mask, prefix.attention_mask.new_zeros(p, chunk.length)], dim=1)
    out = {"attention_mask": torch.cat([top, chunk.attention_mask]), "prefix_length": 0,
           "blocks": prefix.blocks + [replace(b, sequence=b.sequence + s, start=b.start + p, stop=b.stop + p)
                                      for b in chunk.blocks]}
    offsets = {"index": p, "sample_ids": s,
               "vae_block": int(prefix.vae_grid.shape[0]), "action_block": _num_blocks(prefix.action_block)}
    for f in fields(PackedSequence):
        if f.name in out:
            continue
        a, b = getattr(prefix, f.name), getattr(chunk, f.name)
        if f.name == "sequence_context":
            b = torch.full_like(b, -1)
        elif f.name.endswith("_index"):
            b = b + offsets["index"]
        elif f.name in offsets:
            b = b + offsets[f.name]
        out[f.name] = torch.cat([a, b])
    return PackedSequence(**out)


def _num_blocks(block_ids: torch.Tensor) -> int:
    return int(block_ids.max()) + 1 if block_ids.numel() else 0
