"""VegaModel: the Mixture-of-Transformers of Vega (architecture.md §2, §3, §7) as a transformers model.

The network is a pure function of a :class:`~vega_hf.models.vega.packing.PackedSequence` (no tokenizer, no VAE,
no file I/O): it takes VAE latents, not pixels (the VAE is a separate diffusers ``AutoencoderKL``).

Legend: L chunk tokens, P cached prefix tokens, A = action_dim, D_lat = latent patch token width (64),
N_act / N_vae noisy action / VAE tokens. Flow convention: t = 1 is noise, x_t = (1 - t) x0 + t eps, the
network predicts the velocity v = eps - x0 (``loss_type="velocity"``, the code release) or eps
(``"epsilon"``, the paper's written loss).

Entry points:
  * ``model(packed, generator=g)`` - training forward: noises every noisy block (t = sigmoid(N(0, 1)) per
    block, optional shift for images), returns :class:`VegaOutput` with ``loss``, ``action_loss``,
    ``image_loss``;
  * ``model.build_cache(prefix)`` -> :class:`VegaKVCache`; ``model.forward_chunk(chunk, cache)`` runs new
    tokens (e.g. noisy action blocks at x_t) against a cache without changing it and returns velocities;
    ``forward_chunk(..., return_cache=True)`` also returns the cache extended by the chunk;
  * ``model.forward_packed(packed)`` - the raw network (per-expert final hidden states);
    ``action_head`` / ``image_head`` / ``text_logits`` map hidden states to outputs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
from torch import nn
from transformers import AutoModel, PreTrainedModel, SiglipVisionModel
from transformers import initialization as init
from transformers.models.qwen2.modeling_qwen2 import Qwen2RMSNorm, Qwen2RotaryEmbedding
from transformers.utils import ModelOutput

from .attention import ExpertRouting, GroupedMask, VegaDecoderLayer
from .configuration_vega import EXPERT_NAMES, VegaConfig
from .embeddings import VegaConnector, VegaPositionTable, VegaTimestepEmbedder, encode_vit_patches
from .kv_cache import VegaKVCache
from .packing import PackedSequence


@dataclass
class VegaModelOutput(ModelOutput):
    """Raw network output. ``hidden_states``: final-normed (N_e, D_e) per expert (``routing.names`` order);
    ``cache``: the K/V of this chunk (cache of an uncached input, or the extended cache)."""

    hidden_states: tuple[torch.Tensor, ...] | None = None
    routing: ExpertRouting | None = None
    cache: VegaKVCache | None = None


@dataclass
class VegaChunkOutput(ModelOutput):
    """Velocities of the noisy tokens of a chunk: ``action_velocity`` (B_act, T, A) per noisy action block
    (packing order), ``image_velocity`` (N_vae, D_lat) per noisy VAE token (use
    ``PackedSequence.noisy_latents`` to unpatchify), both in float32; ``cache`` when asked."""

    action_velocity: torch.Tensor | None = None
    image_velocity: torch.Tensor | None = None
    hidden_states: tuple[torch.Tensor, ...] | None = None
    cache: VegaKVCache | None = None


@dataclass
class SequenceLayout:
    """What :meth:`VegaModel.forward_packed` derives from a packed sequence's layout alone (which expert owns
    each token, RoPE ids, mask), not from its values. Denoising steps change only values (x_t, t), so a loop
    computes this once (:meth:`VegaModel.sequence_layout`) and passes it to every step.
    ``key`` holds the layout tensors it was built from; :meth:`matches` checks a sequence by identity."""

    routing: ExpertRouting
    position_embeddings: tuple[torch.Tensor, torch.Tensor]
    mask: object  # the backend's mask (see VegaModel._attention_mask)
    prefix_length: int
    key: tuple[torch.Tensor, ...]

    def matches(self, packed: PackedSequence, prefix_length: int) -> bool:
        return prefix_length == self.prefix_length and all(
            a is b for a, b in zip(self.key, (packed.expert_ids, packed.position_ids, packed.attention_mask)))


@dataclass
class VegaOutput(ModelOutput):
    """Training output: ``loss`` = action_loss_weight * action_loss + image_loss_weight * image_loss (terms
    without loss tokens are None and left out); predictions / targets per noisy token."""

    loss: torch.Tensor | None = None
    action_loss: torch.Tensor | None = None
    image_loss: torch.Tensor | None = None
    action_prediction: torch.Tensor | None = None
    action_target: torch.Tensor | None = None
    image_prediction: torch.Tensor | None = None
    image_target: torch.Tensor | None = None


class VegaPreTrainedModel(PreTrainedModel):
    config: VegaConfig
    config_class = VegaConfig
    base_model_prefix = "vega"
    main_input_name = "packed"
    supports_gradient_checkpointing = True
    _no_split_modules = ["VegaDecoderLayer", "SiglipEncoderLayer"]
    _supports_sdpa = True
    _supports_flex_attn = True
    _supports_attention_backend = True

    def _init_weights(self, module):
        super()._init_weights(module)  # Linear normal(initializer_range) + zero bias, norms to one, RoPE
        if isinstance(module, VegaPositionTable):
            init.copy_(module.pos_embed, module.compute_table())
        elif module is getattr(self, "llm2vae", None):  # zero-init head back to latent patches (BAGEL)
            init.zeros_(module.weight)
            init.zeros_(module.bias)
        elif hasattr(module, "position_embedding") and hasattr(module, "position_ids"):  # SigLIP embeddings
            init.copy_(module.position_ids, torch.arange(module.position_ids.shape[-1]).expand((1, -1)))

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path, *args, allow_missing_weights: bool = False, **kwargs):
        """transformers' loading, but a checkpoint that lacks model tensors is an error, not random weights.

        transformers initialises a tensor the checkpoint lacks randomly and only logs it; here that raises a
        ``ValueError`` naming the missing tensors, unless the caller asks for it: ``allow_missing_weights=True``
        (e.g. fine-tuning with a newly added expert), or ``output_loading_info=True``, which returns
        ``(model, info)`` with ``info["missing_keys"]`` for the caller to check (the transformers way).
        Conversion from BAGEL is unaffected: it writes its fresh act expert into the checkpoint.
        A VegaPipeline folder (weights in ``model/``) gets an error that says so.
        """
        path = os.fspath(pretrained_model_name_or_path) if isinstance(pretrained_model_name_or_path, os.PathLike) \
            else pretrained_model_name_or_path
        if (isinstance(path, str) and kwargs.get("subfolder") in (None, "") and os.path.isdir(path)
                and os.path.isfile(os.path.join(path, "model_index.json"))
                and not os.path.isfile(os.path.join(path, "config.json"))):
            raise ValueError(f"pretrained_model_name_or_path: {path!r} is a VegaPipeline folder; its model is in "
                             f"'model/': pass subfolder='model' ({cls.__name__}.from_pretrained(path, "
                             "subfolder='model')), or load the whole pipeline with VegaPipeline.from_pretrained(path)")
        want_info = kwargs.pop("output_loading_info", False)
        model, info = super().from_pretrained(pretrained_model_name_or_path, *args, output_loading_info=True, **kwargs)
        missing = sorted(info.get("missing_keys") or ())
        if missing and not (allow_missing_weights or want_info):
            shown = ", ".join(missing[:20]) + (f", ... ({len(missing)} in all)" if len(missing) > 20 else "")
            raise ValueError(f"pretrained_model_name_or_path: the checkpoint at {path!r} is missing {len(missing)} "
                             f"tensor(s) of {cls.__name__}: {shown}. They would be randomly initialised; pass "
                             "allow_missing_weights=True to accept that, or output_loading_info=True to get them "
                             "listed with the model")
        return (model, info) if want_info else model


class VegaModel(VegaPreTrainedModel):
    """Vega: und / gen / act experts over one packed token sequence (see the module docstring)."""

    def __init__(self, config: VegaConfig):
        super().__init__(config)
        config.validate_vega()
        und = config.und_config.hidden_size
        gen = config.gen_config.hidden_size
        planner = config.planner_hidden_size
        self.embed_tokens = nn.Embedding(config.vocab_size, und)
        self.vit_model = SiglipVisionModel(config.vision_config)
        self.connector = VegaConnector(config.vision_config.hidden_size, und, config.connector_act)
        self.vit_pos_embed = VegaPositionTable("2d", config.vit_max_patches_per_side, und)
        self.vae2llm = nn.Linear(config.latent_token_dim, gen)
        self.llm2vae = nn.Linear(gen, config.latent_token_dim)
        self.time_embedder = VegaTimestepEmbedder(gen, config.timestep_frequencies)
        self.latent_pos_embed = VegaPositionTable("2d", config.max_latent_size, gen)
        self.act2embed = nn.Linear(config.action_dim, planner)
        self.embed2act = nn.Linear(planner, config.action_dim)
        self.action_time_embedder = VegaTimestepEmbedder(planner, config.timestep_frequencies)
        self.action_pos_embed = VegaPositionTable("1d", config.max_action_positions, planner)
        self.layers = nn.ModuleList(VegaDecoderLayer(config, i) for i in range(config.num_hidden_layers))
        self.norm = nn.ModuleDict({n: Qwen2RMSNorm(config.expert_config(n).hidden_size, eps=config.rms_norm_eps)
                                   for n in config.expert_names})
        self.rotary_emb = Qwen2RotaryEmbedding(config)
        self.lm_head = nn.Linear(und, config.vocab_size, bias=False)
        self.post_init()

    def get_input_embeddings(self):
        return self.embed_tokens

    def set_input_embeddings(self, value):
        self.embed_tokens = value

    # ------------------------------------------------------------------------------------------ embedding
    def embed(self, packed: PackedSequence, routing: ExpertRouting) -> list[torch.Tensor]:
        """Input embeddings per expert: a list of (N_e, D_e) tensors in ``routing.names`` order."""
        dtype = self.embed_tokens.weight.dtype
        names = routing.names
        sources: dict[str, list[tuple[torch.Tensor, torch.Tensor]]] = {n: [] for n in names}
        if packed.text_ids.numel():
            emb = self.embed_tokens(packed.text_ids)
            experts = packed.expert_ids[packed.text_index]
            for n in names:
                sel = experts == EXPERT_NAMES.index(n)
                # Text ids routed to a narrower expert (only the action markers of action_marker_expert="act", the
                # vega-hf 0.1 routing) read the first D_e columns of their row. The release's markers are und.
                sources[n].append((packed.text_index[sel], emb[sel, : self.config.expert_config(n).hidden_size]))
        if packed.vit_patches.numel():
            feats = encode_vit_patches(self.vit_model, packed.vit_patches.to(dtype), packed.vit_position_ids,
                                       packed.vit_grid)
            x = self.connector(feats) + self.vit_pos_embed(packed.vit_position_ids).to(dtype)
            sources["und"].append((packed.vit_index, x))
        if packed.vae_tokens.numel():
            x = (self.vae2llm(packed.vae_tokens.to(dtype)) + self.time_embedder(packed.vae_timesteps)
                 + self.latent_pos_embed(packed.vae_position_ids).to(dtype))
            sources["gen"].append((packed.vae_index, x))
        if packed.action_tokens.numel():
            x = (self.act2embed(packed.action_tokens.to(dtype)) + self.action_time_embedder(packed.action_timesteps)
                 + self.action_pos_embed(packed.action_position_ids).to(dtype))
            sources[self.config.planner_expert].append((packed.action_index, x))
        hidden = []
        for n, idx in zip(names, routing.index):
            width = self.config.expert_config(n).hidden_size
            sources[n].append((idx[:0], self.embed_tokens.weight.new_zeros(0, width)))  # keeps cat non-empty
            positions = torch.cat([p for p, _ in sources[n]])
            if len(positions) != len(idx):
                raise ValueError(f"expert {n}: {len(idx)} tokens routed but {len(positions)} embedded")
            # Each routed token is embedded exactly once: sorting by row gives the expert's (N_e, D_e) tensor.
            hidden.append(torch.cat([v for _, v in sources[n]])[torch.argsort(routing.row[positions])])
        return hidden

    def _attention_mask(self, mask: torch.Tensor, prefix_length: int = 0):
        """(L, P + L) bool -> the backend's form: (1, 1, L, P + L) bool, a BlockMask for flex_attention, or,
        for a chunk against a cache, a :class:`GroupedMask` when most prefix columns are hidden from most rows."""
        if prefix_length and self.config._attn_implementation != "flex_attention":
            grouped = GroupedMask.from_dense(mask, prefix_length)
            if grouped is not None:
                return grouped
        if self.config._attn_implementation == "flex_attention":
            from torch.nn.attention.flex_attention import create_block_mask

            dense = mask

            def mask_mod(b, h, q_idx, kv_idx):
                return dense[q_idx, kv_idx]

            return create_block_mask(mask_mod, None, None, mask.shape[0], mask.shape[1], device=mask.device)
        return mask[None, None]

    # ---------------------------------------------------------------------------------------- the network
    def sequence_layout(self, packed: PackedSequence, prefix_length: int = 0) -> SequenceLayout:
        """The value-independent part of a forward over ``packed`` (on the model's device) against a prefix of
        ``prefix_length`` cached tokens: expert routing, RoPE (cos, sin) and the backend's mask."""
        routing = ExpertRouting.from_expert_ids(packed.expert_ids, self.config.expert_names)
        position_embeddings = self.rotary_emb(self.embed_tokens.weight, packed.position_ids[None])
        mask = self._attention_mask(packed.attention_mask, prefix_length)
        key = (packed.expert_ids, packed.position_ids, packed.attention_mask)
        return SequenceLayout(routing, position_embeddings, mask, prefix_length, key)

    def forward_packed(self, packed: PackedSequence, cache: VegaKVCache | None = None,
                       return_cache: bool = False, layout: SequenceLayout | None = None) -> VegaModelOutput:
        """Run the decoder over ``packed`` (optionally against a fixed prefix ``cache``).

        ``layout``: a :class:`SequenceLayout` from an earlier call on a sequence with the same layout tensors
        (e.g. the previous denoising step's chunk); recomputed when it does not match ``packed``.

        Returns per-expert final-normed hidden states; with ``return_cache`` also the cache of ``packed``
        (uncached input) or ``cache`` extended by ``packed``. ``cache`` itself is never modified.
        """
        if cache is not None and packed.prefix_length != cache.length:
            raise ValueError(f"packed was built against a prefix of {packed.prefix_length} tokens but the cache "
                             f"holds {cache.length}; pack it with prefix=cache.state")
        if cache is None and packed.prefix_length:
            raise ValueError("packed has prefix columns; pass the matching cache")
        if packed.expert_ids.device != self.device:
            packed = packed.to(self.device)
        prefix_length = 0 if cache is None else cache.length
        if layout is None or not layout.matches(packed, prefix_length):
            layout = self.sequence_layout(packed, prefix_length)
        routing, position_embeddings, mask = layout.routing, layout.position_embeddings, layout.mask
        hidden = self.embed(packed, routing)
        new_kv = []
        for i, layer in enumerate(self.layers):
            out = layer(*hidden, routing=routing, position_embeddings=position_embeddings, attention_mask=mask,
                        prefix_kv=None if cache is None else cache.key_values[i], return_kv=return_cache)
            if return_cache:
                *hidden, kv = out
                new_kv.append(kv)
            else:
                hidden = out
        hidden = tuple(self.norm[n](h) for n, h in zip(routing.names, hidden))
        new_cache = None
        if return_cache:
            new_cache = (VegaKVCache(new_kv, packed.prefix_state()) if cache is None
                         else cache.extend(new_kv, packed))
        return VegaModelOutput(hidden_states=hidden, routing=routing, cache=new_cache)

    def gather(self, output: VegaModelOutput, positions: torch.Tensor, expert: str) -> torch.Tensor:
        """Hidden states (N, D_e) of the chunk tokens at ``positions``, all owned by ``expert``."""
        h = output.hidden_states[output.routing.names.index(expert)]
        return h[output.routing.row[positions]]

    def action_head(self, hidden: torch.Tensor) -> torch.Tensor:
        """Planner-expert hidden states (N, D_planner) -> (N, A) action prediction (embed2act)."""
        return self.embed2act(hidden)

    def image_head(self, hidden: torch.Tensor) -> torch.Tensor:
        """Gen-expert hidden states (N, D_gen) -> (N, D_lat) latent-patch prediction (llm2vae)."""
        return self.llm2vae(hidden)

    def text_logits(self, hidden: torch.Tensor) -> torch.Tensor:
        """Und-expert hidden states (N, D_und) -> (N, vocab) logits (lm_head)."""
        return self.lm_head(hidden)

    def predictions(self, output: VegaModelOutput, packed: PackedSequence) -> tuple[torch.Tensor, torch.Tensor]:
        """Head outputs at the noisy tokens: (N_act, A) and (N_vae, D_lat), float32, in sequence order."""
        act_pos = packed.action_index[packed.action_noisy]
        vae_pos = packed.vae_index[packed.vae_noisy]
        act = self.action_head(self.gather(output, act_pos, self.config.planner_expert)).float()
        img = self.image_head(self.gather(output, vae_pos, "gen")).float()
        return act, img

    # -------------------------------------------------------------------------------------- KV-cache API
    def build_cache(self, prefix: PackedSequence) -> VegaKVCache:
        """Run an uncached prefix (e.g. several CFG contexts packed together) and keep its keys / values."""
        return self.forward_packed(prefix, return_cache=True).cache

    def forward_chunk(self, chunk: PackedSequence, cache: VegaKVCache, return_cache: bool = False,
                      layout: SequenceLayout | None = None) -> VegaChunkOutput:
        """Run ``chunk`` (packed with ``prefix=cache.state``) against ``cache``; velocities of its noisy tokens.

        ``cache`` is not modified, so every denoising step reuses it; ``return_cache=True`` adds the cache
        extended by this chunk (e.g. after a clean planned-action block, for image generation).
        """
        chunk = chunk.to(self.device) if chunk.expert_ids.device != self.device else chunk
        out = self.forward_packed(chunk, cache=cache, return_cache=return_cache, layout=layout)
        act, img = self.predictions(out, chunk)
        act = chunk.noisy_action_blocks(act) if act.numel() else None
        return VegaChunkOutput(action_velocity=act, image_velocity=img if img.numel() else None,
                               hidden_states=out.hidden_states, cache=out.cache)

    # ----------------------------------------------------------------------------------- training forward
    def forward(self, packed: PackedSequence, generator: torch.Generator | None = None,
                return_dict: bool = True, noise: dict | None = None) -> VegaOutput | tuple:
        """Training forward (rectified flow). ``packed`` holds x0 in its noisy blocks; this samples one t per
        noisy block (t = sigmoid(N(0, 1)); images shifted by ``config.image_timestep_shift``) and the noise
        from ``generator``, and returns the per-token MSE averaged over loss tokens.

        ``noise`` injects them instead (e.g. to compare with another implementation): ``action_t`` (B_act,)
        / ``image_t`` (B_vae,) final t per noisy block (no shift applied), ``action_eps`` (N_act, A) /
        ``image_eps`` (N_vae, D_lat) per noisy token, in packing order; a kind without loss tokens needs none."""
        if packed.expert_ids.device != self.device:
            packed = packed.to(self.device)
        noised, act_target, img_target = self.add_noise(packed, generator, noise)
        out = self.forward_packed(noised)
        act_pred, img_pred = self.predictions(out, noised)
        act_loss = ((act_pred - act_target) ** 2).mean(-1).mean() if act_pred.numel() else None
        img_loss = ((img_pred - img_target) ** 2).mean(-1).mean() if img_pred.numel() else None
        terms = [w * l for w, l in ((self.config.action_loss_weight, act_loss), (self.config.image_loss_weight,
                                                                                  img_loss)) if l is not None]
        loss = torch.stack(terms).sum() if terms else None
        result = VegaOutput(loss=loss, action_loss=act_loss, image_loss=img_loss, action_prediction=act_pred,
                            action_target=act_target, image_prediction=img_pred, image_target=img_target)
        return result if return_dict else result.to_tuple()

    def add_noise(self, packed: PackedSequence, generator: torch.Generator | None = None, noise: dict | None = None):
        """Noise the noisy blocks of a training sequence (``noise``: see :meth:`forward`). Returns (noised
        packed, action target (N_act, A), image target (N_vae, D_lat)); targets follow ``config.loss_type``."""
        noise = noise or {}
        acts, act_t, act_target = self._noise(packed.action_tokens, packed.action_noisy, packed.action_block,
                                              generator, 1.0, noise, "action")
        vaes, vae_t, vae_target = self._noise(packed.vae_tokens, packed.vae_noisy, packed.vae_block, generator,
                                              self.config.image_timestep_shift, noise, "image")
        noised = packed.replace(action_tokens=acts, action_timesteps=act_t, vae_tokens=vaes, vae_timesteps=vae_t)
        return noised, act_target, vae_target

    def _noise(self, x0, noisy, block, generator, shift: float, noise: dict, kind: str):
        device = x0.device
        t_noisy, eps_noisy = noise.get(f"{kind}_t"), noise.get(f"{kind}_eps")
        ids = torch.unique(block[noisy])
        for name, value, want in ((f"{kind}_t", t_noisy, (len(ids),)),
                                  (f"{kind}_eps", eps_noisy, (int(noisy.sum()), x0.shape[1]))):
            got = None if value is None else tuple(torch.as_tensor(value).shape)
            if got is not None and got != want:
                raise ValueError(f"noise[{name!r}]: expected shape {want} (per noisy block / token), got {got}")
        gen_device = generator.device if generator is not None else device
        n_blocks = int(block.max()) + 1 if block.numel() else 0
        if t_noisy is None:
            t_block = torch.sigmoid(torch.randn(n_blocks, generator=generator, device=gen_device)).to(device)
            t_block = shift * t_block / (1 + (shift - 1) * t_block)
        else:  # injected: the final t of each noisy block, in order
            t_block = torch.zeros(n_blocks, device=device)
            t_block[ids] = torch.as_tensor(t_noisy, dtype=torch.float32).to(device)
        if eps_noisy is None:
            eps = torch.randn(x0.shape, generator=generator, device=gen_device).to(device)
        else:
            eps = torch.zeros_like(x0)
            eps[noisy] = torch.as_tensor(eps_noisy, dtype=x0.dtype).to(device)
        t = torch.where(noisy, t_block[block], torch.zeros_like(t_block[block]))
        x_t = torch.where(noisy[:, None], (1 - t[:, None]) * x0 + t[:, None] * eps, x0)
        target = eps - x0 if self.config.loss_type == "velocity" else eps
        return x_t, t, target[noisy].float()


def prediction_to_velocity(prediction: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor, loss_type: str,
                           min_one_minus_t: float = 1e-3) -> torch.Tensor:
    """Convert a head output to the flow velocity v = eps - x0. ``velocity``: unchanged. ``epsilon``:
    x0 = (x_t - t eps) / (1 - t), so v = (eps - x_t) / (1 - t); ill-posed at t = 1, hence the clamp."""
    if loss_type == "velocity":
        return prediction
    if loss_type != "epsilon":
        raise ValueError(f"loss_type must be 'velocity' or 'epsilon', got {loss_type!r}")
    return (prediction - x_t) / (1 - t).clamp(min=min_one_minus_t)


# Registered on import, so AutoModel.from_pretrained of a saved folder needs no trust_remote_code.
AutoModel.register(VegaConfig, VegaModel, exist_ok=True)
