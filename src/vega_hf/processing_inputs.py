"""Input preparation shared by training and inference: images, patches, actions, prompts and tokenizers.

Conventions:
  * pixels fed to the model are float32 in [-1, 1], channels first (3, H, W);
  * images are resized with antialiased bicubic so the long side equals the max size and each side is a
    multiple of the stride (16 for the VAE: 8x downsampling x 2x2 patches; 14 for the ViT): 1920x1080 ->
    VAE 256x144, ViT 224x126 in the 7B preset;
  * patches are flattened (row-in-patch, col-in-patch, channel), as BAGEL's patchify does for both the ViT
    pixels and the VAE latents;
  * actions are per-step deltas (dx, dy, dtheta), each in the frame of the previous pose
    (:mod:`vega_hf.poses`), normalised as ``(delta - prior) / action_std``; the prior is ``action_mean``
    (the paper) or, with ``action_prior="constant_velocity"``, the last past delta repeated, so that an
    all-zero plan continues the ego's current speed and yaw rate (a stopped car stays exactly stopped); with
    ``action_dx_knee`` dx is companded first (:func:`to_action_space`) and mean / std / prior live in that space.
"""

from __future__ import annotations

import numpy as np
import torch

from . import poses as P
from .configuration_vega import SPECIAL_TOKENS, VegaConfig

# ---------------------------------------------------------------------------------------------------- images


def to_float_image(image) -> torch.Tensor:
    """A PIL RGB image, a (H, W, 3) uint8 array or a (3, H, W) tensor (uint8, or float in [0, 1]) ->
    (3, H, W) float32 in [0, 1]."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover
        Image = None
    if Image is not None and isinstance(image, Image.Image):
        if image.mode != "RGB":
            raise ValueError(f"image must be an RGB PIL image, got mode {image.mode!r}")
        image = np.asarray(image)
    if isinstance(image, np.ndarray):
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"numpy image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
        return torch.from_numpy(np.array(image, copy=True)).permute(2, 0, 1).float() / 255.0
    if isinstance(image, torch.Tensor):
        if image.ndim != 3 or image.shape[0] != 3:
            raise ValueError(f"tensor image must be (3, H, W), got {tuple(image.shape)}")
        return image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
    raise ValueError(f"image must be a PIL image, numpy array or torch tensor, got {type(image).__name__}")


def fit_size(width: int, height: int, max_size: int, stride: int) -> tuple[int, int]:
    """(width, height) scaled so the long side is ``max_size``, each side rounded to a multiple of ``stride``
    (at least one stride)."""
    scale = max_size / max(width, height)
    snap = lambda v: max(stride, int(round(v * scale / stride)) * stride)  # noqa: E731
    return min(snap(width), max_size // stride * stride), min(snap(height), max_size // stride * stride)


def resize_image(image, max_size: int, stride: int) -> torch.Tensor:
    """Any image accepted by :func:`to_float_image` -> (3, h, w) float32 in [-1, 1], antialiased bicubic."""
    x = to_float_image(image)
    w, h = fit_size(x.shape[2], x.shape[1], max_size, stride)
    if (h, w) != tuple(x.shape[1:]):
        x = torch.nn.functional.interpolate(x[None], size=(h, w), mode="bicubic", antialias=True,
                                            align_corners=False)[0]
    return x.clamp(0.0, 1.0) * 2.0 - 1.0


def preprocess_frames(images, config: VegaConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """K frames -> (VAE input pixels (K, 3, Hv, Wv), ViT pixels (K, 3, Ht, Wt)), both in [-1, 1]."""
    images = [to_float_image(im) for im in images]  # decode each full-size frame once, resize it twice
    vae = torch.stack([resize_image(im, config.vae_image_max_size, config.vae_stride) for im in images])
    vit = torch.stack([resize_image(im, config.vit_image_max_size, config.vision_config.patch_size) for im in images])
    return vae, vit


def vae_encode(vae, pixels: torch.Tensor, sample: bool = False, generator: torch.Generator | None = None):
    """(K, 3, H, W) pixels in [-1, 1] -> (K, C, H/8, W/8) model latents ``scale * (z - shift)`` (FLUX).

    ``sample=False`` takes the posterior mean (deterministic); ``sample=True`` samples it as the release does.
    """
    dist = vae.encode(pixels.to(vae.dtype)).latent_dist
    z = dist.sample(generator) if sample else dist.mode()
    shift = getattr(vae.config, "shift_factor", None) or 0.0
    return (z - shift) * vae.config.scaling_factor


def vae_decode(vae, latents: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`vae_encode`: (K, C, h, w) model latents -> (K, 3, 8h, 8w) pixels in about [-1, 1]."""
    shift = getattr(vae.config, "shift_factor", None) or 0.0
    return vae.decode(latents.to(vae.dtype) / vae.config.scaling_factor + shift).sample


# --------------------------------------------------------------------------------------------------- patches


def patchify(x: torch.Tensor, patch: int) -> tuple[torch.Tensor, tuple[int, int]]:
    """(C, H, W) -> ((H/p * W/p, p * p * C) tokens in row-major grid order, (H/p, W/p) grid)."""
    c, height, width = x.shape
    if height % patch or width % patch:
        raise ValueError(f"spatial size {(height, width)} must be a multiple of the patch size {patch}")
    h, w = height // patch, width // patch
    tokens = x.reshape(c, h, patch, w, patch).permute(1, 3, 2, 4, 0).reshape(h * w, patch * patch * c)
    return tokens, (h, w)


def unpatchify(tokens: torch.Tensor, grid: tuple[int, int], patch: int, channels: int) -> torch.Tensor:
    """Inverse of :func:`patchify`: (h * w, p * p * C) -> (C, h * p, w * p)."""
    h, w = grid
    x = tokens.reshape(h, w, patch, patch, channels).permute(4, 0, 2, 1, 3)
    return x.reshape(channels, h * patch, w * patch)


def grid_position_ids(grid: tuple[int, int], side: int) -> torch.Tensor:
    """Crop-style ids ``row * side + col`` of an (h, w) grid (top-left crop of a side x side table)."""
    h, w = grid
    if h > side or w > side:
        raise ValueError(f"grid {grid} exceeds the {side} x {side} position table")
    rows, cols = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    return (rows * side + cols).reshape(-1)


# --------------------------------------------------------------------------------------------------- actions


def to_action_space(deltas, config: VegaConfig):
    """(..., 3) raw deltas -> the space the mean / std apply in: dx companded when ``config.action_dx_knee``
    is set (``sqrt(|dx| k)`` below the knee k, ``(|dx| + k) / 2`` above: continuous, slope 1/2 at k)."""
    k = config.action_dx_knee
    if k is None:
        return deltas
    xp, a = P._lib(deltas), abs(deltas[..., :1])
    dx = xp.where(a < k, (a * k) ** 0.5, (a + k) / 2) * ((deltas[..., :1] > 0) * 2.0 - 1.0)
    return xp.concatenate([dx, deltas[..., 1:]], axis=-1)


def from_action_space(values, config: VegaConfig):
    """Inverse of :func:`to_action_space`."""
    k = config.action_dx_knee
    if k is None:
        return values
    xp, a = P._lib(values), abs(values[..., :1])
    dx = xp.where(a < k, a * a / k, 2 * a - k) * ((values[..., :1] > 0) * 2.0 - 1.0)
    return xp.concatenate([dx, values[..., 1:]], axis=-1)


def normalise(deltas, config: VegaConfig):
    """(..., 3) raw deltas (m, m, rad per 0.5 s step) -> normalised ``(space(delta) - mean) / std``."""
    return P.normalise_actions(to_action_space(deltas, config), config.action_mean, config.action_std)


def denormalise(actions, config: VegaConfig):
    """(..., 3) normalised actions -> raw deltas (inverse of :func:`normalise`)."""
    return from_action_space(P.denormalise_actions(actions, config.action_mean, config.action_std), config)


def _prior(deltas, config: VegaConfig, past_deltas):
    """What the normalised actions are offsets from, in the action space (:func:`to_action_space`),
    broadcastable to ``deltas`` (..., T, 3): ``action_mean`` for ``action_prior="mean"``; the last of
    ``past_deltas`` (..., K-1, 3) (raw, oldest first) for ``"constant_velocity"``."""
    if config.action_prior == "mean":
        value = config.action_mean
    elif past_deltas is None:
        raise ValueError("past_deltas: required with config.action_prior='constant_velocity' (the plan is an "
                         "offset from the last past action); got None")
    else:
        value = past_deltas[..., -1:, :]
    if isinstance(deltas, torch.Tensor):
        value = torch.as_tensor(value, dtype=deltas.dtype, device=deltas.device)
    else:
        value = np.asarray(value, dtype=deltas.dtype)
    return value if config.action_prior == "mean" else to_action_space(value, config)


def plan_to_actions(plan_poses, config: VegaConfig, past_deltas=None):
    """(..., T, 3) future poses in the current ego frame -> (..., T, 3) normalised per-step deltas
    ``(space(delta) - prior) / action_std`` (prior: see :func:`_prior`; ``past_deltas`` (..., K-1, 3) raw)."""
    deltas = to_action_space(P.poses_to_deltas(plan_poses), config)
    return P.normalise_actions(deltas, _prior(deltas, config, past_deltas), config.action_std)


def actions_to_plan(actions, config: VegaConfig, past_deltas=None):
    """(..., T, 3) normalised deltas -> (..., T, 3) poses (x, y, heading) in the current ego frame; inverse
    of :func:`plan_to_actions` for the same ``past_deltas``."""
    zero = [0.0] * config.action_dim
    space = P.denormalise_actions(actions, zero, config.action_std) + _prior(actions, config, past_deltas)
    return P.deltas_to_poses(from_action_space(space, config))


def past_actions_from_poses(history_poses, config: VegaConfig):
    """(..., K, 3) history poses (oldest first, ego frame) -> (..., K-1, 3) normalised deltas k -> k+1."""
    return normalise(P.poses_to_deltas(history_poses[..., 1:, :], start=history_poses[..., 0, :]), config)


# ----------------------------------------------------------------------------------------- prompt / tokens


def build_prompt(config: VegaConfig, instruction: str | None, future_index: int | None = None) -> str:
    """The prompt text (architecture.md §5); ``future_index`` (0 = +0.5 s) is named only for
    ``world_model="random_frame"``."""
    if instruction is None or not instruction.strip():
        instruction = config.default_instruction
    text = config.prompt_template.format(instruction=instruction)
    if config.world_model == "random_frame" and future_index is not None:
        text += config.future_frame_template.format(step=future_index + 1)
    return text


def _truncate_text(tokenizer, text: str, max_tokens: int) -> tuple[str, bool]:
    enc = tokenizer(text, add_special_tokens=False, return_offsets_mapping=True)
    if len(enc["input_ids"]) <= max_tokens:
        return text, False
    return text[: enc["offset_mapping"][max_tokens - 1][1]], True


def tokenize_prompt(config: VegaConfig, tokenizer, instruction: str | None,
                    future_index: int | None = None) -> tuple[list[int], bool]:
    """Token ids of the instruction block: ``[im_start] + prompt + [im_end]``.

    The instruction is cut to ``config.max_instruction_tokens`` tokens (the whole prompt is then tokenized
    as one string, as the release does). Returns ``(ids, truncated)``; callers warn when truncated.
    """
    truncated = False
    if instruction is not None and instruction.strip():
        instruction, truncated = _truncate_text(tokenizer, instruction, config.max_instruction_tokens)
    ids = tokenizer(build_prompt(config, instruction, future_index), add_special_tokens=False)["input_ids"]
    return [config.im_start_token_id, *ids, config.im_end_token_id], truncated


def check_tokenizer(config: VegaConfig, tokenizer) -> None:
    """Raise ``ValueError`` when the tokenizer's marker ids differ from the config's."""
    bad = []
    for name, token in SPECIAL_TOKENS.items():
        want = getattr(config, f"{name}_token_id")
        if want is None:
            continue
        got = tokenizer.convert_tokens_to_ids(token)
        if got != want:
            bad.append(f"{token}: tokenizer {got}, config {name}_token_id {want}")
    if bad:
        raise ValueError("tokenizer and config disagree on special tokens: " + "; ".join(bad))
    if len(tokenizer) > config.vocab_size:
        raise ValueError(f"tokenizer has {len(tokenizer)} tokens but config.vocab_size is {config.vocab_size}")


# Qwen2's pre-tokenizer split pattern (numbers one digit at a time, contractions, words, punctuation runs).
_QWEN2_SPLIT = (r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|"
                r"\s*[\r\n]+|\s+(?!\S)|\s+")


def train_tokenizer(texts, vocab_size: int = 320):
    """Train a small byte-level BPE tokenizer offline (Qwen2 normaliser / pre-tokeniser) on ``texts``.

    The special tokens of :data:`SPECIAL_TOKENS` get ids 0..6 in that order, the layout of
    ``VegaConfig.tiny()`` / ``VegaConfig.small()``. Returns a ``transformers.PreTrainedTokenizerFast``.
    """
    from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    specials = list(SPECIAL_TOKENS.values())
    tok = Tokenizer(models.BPE())
    tok.normalizer = normalizers.NFC()
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(_QWEN2_SPLIT), behavior="isolated"),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
    ])
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=specials, show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(list(texts), trainer)
    pad = SPECIAL_TOKENS["pad"]
    return PreTrainedTokenizerFast(tokenizer_object=tok, eos_token=pad, pad_token=pad,
                                   extra_special_tokens=[t for t in specials if t != pad])
