"""Sequence packing: the sequence plan of Vega (architecture.md §5), shared by training and inference.

A sample (or a CFG context) is a list of :class:`Block` s. :func:`pack` lays several of them out as ONE token
sequence with an explicit boolean attention mask in which sequences never see each other, and returns a
:class:`PackedSequence`: everything :class:`~vega_hf.models.vega.modeling_vega.VegaModel` needs, as tensors.

Legend of axes
--------------
    L      tokens of this packed chunk            P      cached prefix tokens the chunk attends to (0: none)
    S      sequences packed together (samples, or CFG contexts / continuations of a cached prefix)
    N_txt  tokens embedded from token ids (text and every block marker)
    N_vit  ViT patches (D_vit = 14 * 14 * 3 pixels)      N_vae  VAE latent tokens (D_lat = 2 * 2 * C = 64)
    N_act  action tokens (A = action_dim = 3)            B_vae / B_act  VAE / action blocks in the chunk

Rules (architecture.md §5)
--------------------------
* Blocks: text (``im_start`` + prompt + ``im_end``, causal inside), ViT image and VAE image
  (``vision_start`` + tokens + ``vision_end``), action (``action_start`` + steps + ``action_end``); full
  attention inside non-text blocks.
* Experts: text, ViT tokens and every marker (image and action markers) -> und, as in the release; VAE
  tokens -> gen; action tokens -> the planner expert (``config.planner_expert``). With
  ``config.action_marker_expert="act"`` (vega-hf 0.1 models only) the action markers go to the planner too.
* Mask: block lower-triangular; a block sees every earlier block of its own sequence except noisy ones; a
  noisy block's columns are hidden from every other block; sequences never see each other.
* RoPE ids: text ids are consecutive; all tokens of an image / action block share one id; a noisy block does
  not advance the counter (its clean copy reuses the id); a condition-dropped non-text block still advances
  it; a dropped text block does not.
* Continuous inputs carry their own positions: crop ids ``row * side + col`` for images (side 70 for the
  ViT, 64 for the VAE), the step index for actions; and a timestep t in [0, 1] (t = 1 is noise; clean = 0).

Worked example (``tests/test_processing.py`` checks it against a hand-written matrix)
-----------------------------------------------------------------------------------
One history frame with a 1x2 VAE latent grid and 1x2 ViT patches, a 1-token prompt, ``action_horizon=2``,
world model on. 23 tokens (``*`` = noisy: loss block, invisible to other blocks)::

    idx   0  1  2  3 | 4  5  6  7 | 8  9 10 | 11 12 13 14 | 15 16 17 18 | 19 20 21 22
    block VAE frame  | ViT frame  | text    | *action     | clean action| *future VAE
    token vs v  v  ve| vs p  p  ve| is w ie | as a  a  ae | as a  a  ae | vs v  v  ve
    exprt U  G  G  U | U  U  U  U | U  U  U | U  A  A  U  | U  A  A  U  | U  G  G  U
    rope  0  0  0  0 | 1  1  1  1 | 2  3  4 | 5  5  5  5  | 5  5  5  5  | 6  6  6  6

    mask rows (True columns): VAE 0-3 -> 0-3; ViT 4-7 -> 0-7; text row i (8-10) -> 0..i;
    *action 11-14 -> 0-14; clean action 15-18 -> 0-10, 15-18; *future VAE 19-22 -> 0-10, 15-22.

Condition dropout (training, per sample): text (p 0.3) removes the text block; vision (p 0.3) removes all
history VAE + ViT blocks but keeps their RoPE ids; clean action (p 0.1) removes the clean action copy and,
with interleaved history, the past-action blocks (one modality is dropped or kept jointly, paper §3.3; the
release's ``act_cond_dropout_prob``). The same dropped blocks (no tokens, RoPE ids kept) make the inference
context without past actions (``config.past_actions_droppable``: a call without them, and the no-past-action
context of action guidance).

KV-cache layout
---------------
A prefix (e.g. the three CFG contexts of a scene) is packed with ``pack(contexts)``; its
:meth:`PackedSequence.prefix_state` says which prefix columns each context may see and the next RoPE id of
each context. ``pack(continuations, prefix=state, contexts=[c0, c1, ...])`` then packs new blocks that
continue context ``c_i`` (e.g. one noisy action block per context and trajectory): their mask has shape
(L, P + L) and rows see exactly what they would see in one uncached sequence. :func:`join` builds that
equivalent uncached sequence (the no-cache reference).
"""

from __future__ import annotations

import torch

from .configuration_vega import VegaConfig
from .packing import Block
from .tokenization import tokenize_prompt

# --------------------------------------------------------------------------------------- sequence builders


def select_future_index(config: VegaConfig, generator: torch.Generator | None = None) -> int | None:
    """Index (0 = +0.5 s) of the future frame the world model predicts: ``None`` without world model, the
    plan end / next frame for those modes, uniform over the horizon for ``random_frame``."""
    if config.world_model == "random_frame":
        return int(torch.randint(config.action_horizon, (), generator=generator))
    return config.future_frame_index


def history_blocks(config: VegaConfig, history_latents, history_pixels, past_actions=None,
                   drop_vision: bool = False, drop_past_actions: bool = False) -> list[Block]:
    """Blocks of K history frames, oldest first: per frame a VAE block then a ViT block, and with
    ``history_actions="interleave"`` a clean 1-step action block (delta k -> k+1) after each frame but the last.

    Args:
        history_latents: (K, C, h, w) VAE latents; history_pixels: (K, 3, H, W) ViT pixels in [-1, 1];
        past_actions: (K-1, A) normalised deltas, required when actions are interleaved, except that
            ``drop_past_actions`` may go without them: the dropped blocks carry no tokens, only their RoPE ids,
            so the context without past actions at inference is token for token the training sample whose past
            actions were dropped.
    """
    k = len(history_latents)
    if k < 1 or len(history_pixels) != k:
        raise ValueError(f"history_latents and history_pixels must hold the same number (>= 1) of frames, got "
                         f"{k} and {len(history_pixels)}")
    interleave = config.history_actions == "interleave"
    if interleave and not (drop_past_actions and past_actions is None):
        if past_actions is None or tuple(past_actions.shape) != (k - 1, config.action_dim):
            got = None if past_actions is None else tuple(past_actions.shape)
            raise ValueError(f"past_actions must be ({k - 1}, {config.action_dim}) with "
                             f"history_actions='interleave', got {got}")
    elif past_actions is not None:
        raise ValueError("past_actions was given but config.history_actions is 'none'")
    blocks = []
    for i in range(k):
        blocks.append(Block("vae", history_latents[i], dropped=drop_vision, name=f"history_vae_{i}"))
        blocks.append(Block("vit", history_pixels[i], dropped=drop_vision, name=f"history_vit_{i}"))
        if interleave and i < k - 1:
            step = None if past_actions is None else past_actions[i:i + 1]
            blocks.append(Block("action", step, dropped=drop_past_actions, name=f"past_action_{i}"))
    return blocks


def prompt_block(config: VegaConfig, tokenizer, instruction: str | None, future_index: int | None = None,
                 dropped: bool = False, training: bool = False) -> tuple[Block, bool]:
    """The instruction block and whether the instruction was truncated (see ``tokenize_prompt``; ``training``
    always rstrips the prompt, inference keeps a trailing space with ``config.prompt_trailing_space``)."""
    ids, truncated = tokenize_prompt(config, tokenizer, instruction, future_index, training=training)
    return Block("text", ids, dropped=dropped, name="instruction"), truncated


def noisy_action_block(config: VegaConfig, actions: torch.Tensor, timestep: float = 1.0) -> Block:
    """The plan to denoise: (T, A) x_t at noise level ``timestep`` (x0 targets in training)."""
    _check_shape("actions", actions, (config.action_horizon, config.action_dim))
    return Block("action", actions, noisy=True, timestep=timestep, name="noisy_action")


def clean_action_block(config: VegaConfig, actions: torch.Tensor, dropped: bool = False) -> Block:
    """The clean plan (T, A) the future image is conditioned on (t = 0)."""
    _check_shape("actions", actions, (config.action_horizon, config.action_dim))
    return Block("action", actions, dropped=dropped, name="clean_action")


def noisy_image_block(config: VegaConfig, latent: torch.Tensor, timestep: float = 1.0) -> Block:
    """The future image to denoise: (C, h, w) latent x_t at noise level ``timestep`` (x0 in training)."""
    return Block("vae", latent, noisy=True, timestep=timestep, name="noisy_future_vae")


def _check_shape(name: str, x, shape: tuple) -> None:
    if tuple(x.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(x.shape)}")


def build_context(config: VegaConfig, tokenizer, *, history_latents, history_pixels, instruction: str | None,
                  past_actions=None, drop_text: bool = False, drop_vision: bool = False,
                  drop_past_actions: bool = False, future_index: int | None = None) -> list[Block]:
    """Blocks of one inference context (history + instruction, no noisy block): the CFG contexts are
    cond (default), no-text (``drop_text``), no-image (``drop_vision``) and no-past-action
    (``drop_past_actions``; also the cond context of a call without past actions). Its next RoPE id is r."""
    blocks = history_blocks(config, history_latents, history_pixels, past_actions, drop_vision=drop_vision,
                            drop_past_actions=drop_past_actions)
    blocks.append(prompt_block(config, tokenizer, instruction, future_index, dropped=drop_text)[0])
    return blocks


def build_training_sample(config: VegaConfig, tokenizer, *, history_latents, history_pixels,
                          instruction: str | None, target_actions: torch.Tensor, future_latent=None,
                          future_index: int | None = None, past_actions=None,
                          generator: torch.Generator | None = None, condition_dropout: bool = True) -> list[Block]:
    """Blocks of one training sample (architecture.md §5 and §7).

    Args:
        history_latents / history_pixels / past_actions: see :func:`history_blocks`
            (``config.frames_per_sequence`` frames).
        target_actions: (T, A) normalised plan (the noisy action block's x0).
        future_latent: (C, h, w) latent of future frame ``future_index`` (see :func:`select_future_index`);
            required with a world model, refused without.
        generator: draws the condition dropout (text, vision, clean action; independent per sample).
    """
    if len(history_latents) != config.frames_per_sequence:
        raise ValueError(f"history_latents must hold config.frames_per_sequence={config.frames_per_sequence} "
                         f"frames, got {len(history_latents)}")
    u = torch.rand(3, generator=generator)  # always drawn, so the stream does not depend on the probabilities
    drop_text = condition_dropout and bool(u[0] < config.text_dropout_prob)
    drop_vision = condition_dropout and bool(u[1] < config.vision_dropout_prob)
    drop_action = condition_dropout and bool(u[2] < config.action_dropout_prob)
    if config.world_model == "none":
        if future_latent is not None:
            raise ValueError("future_latent was given but config.world_model is 'none'")
    else:
        if future_latent is None:
            raise ValueError(f"future_latent is required with world_model={config.world_model!r}")
        fixed = config.future_frame_index
        if fixed is not None and future_index not in (None, fixed):
            raise ValueError(f"future_index must be {fixed} for world_model={config.world_model!r}, got {future_index}")
        future_index = fixed if fixed is not None else future_index
        if future_index is None or not 0 <= future_index < config.action_horizon:
            raise ValueError(f"future_index must be in [0, {config.action_horizon}) for world_model='random_frame', "
                             f"got {future_index}")
    if config.history_actions == "interleave" and past_actions is None:  # dropped or not: drawn here, not given
        raise ValueError(f"past_actions must be ({len(history_latents) - 1}, {config.action_dim}) in a training "
                         "sample with history_actions='interleave', got None (condition dropout drops them)")
    blocks = history_blocks(config, history_latents, history_pixels, past_actions,
                            drop_vision=drop_vision, drop_past_actions=drop_action)
    blocks.append(prompt_block(config, tokenizer, instruction, future_index, dropped=drop_text, training=True)[0])
    blocks.append(noisy_action_block(config, torch.as_tensor(target_actions, dtype=torch.float32)))
    if config.world_model != "none":
        blocks.append(clean_action_block(config, torch.as_tensor(target_actions, dtype=torch.float32),
                                         dropped=drop_action))
        blocks.append(noisy_image_block(config, future_latent))
    return blocks
