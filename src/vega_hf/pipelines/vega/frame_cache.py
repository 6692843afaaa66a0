"""A bounded cache of per-frame history features, for planners called on a sliding window of frames.

A driving stack plans every 0.5 s from the last K = 4 frames, so 3 of a call's 4 frames were seen by the call
before. A frame's VAE latent (posterior mean) and its ViT pixels depend on that frame alone, so they can be
reused exactly; on CPU the VAE encoder is almost all of a plan's time.

Keys: the frame's content (a blake2b digest of its bytes with its type, size / mode / dtype) or an id the caller
gives (``key=``), together with everything else the features depend on (:func:`feature_context`: the VAE's
identity, dtype and device and the image sizes of the model config), so a cache never serves another model's
or another size's features. It assumes frozen weights: clear it after changing the VAE's weights in place.

Exactness: the VAE encodes every frame in a batch of exactly two, cached or not (:func:`~.encoders.encode_in_pairs`):
a frame's bits do not depend on the other frame of its pair (oneDNN; tests/test_frame_cache.py), while a batch
of 16 or more would give it other bits than the batch of 4 a sliding window's call has. A lone miss (or the odd
last frame) is encoded alone in the batched layout when that was checked to give the pair's bits for this VAE
and size, else padded to a pair (the frame twice): :class:`~.encoders.SingleFramePolicy`. So cached plans are
bit-identical to uncached ones, and a sliding-window call at the paper's sizes pays one frame.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np
import torch

from ...models.vega.image_processing import preprocess_frames
from .encoders import SingleFramePolicy, encode_in_pairs


def frame_digest(frame) -> tuple:
    """A content key of one frame: (type, shape / size, mode / dtype, blake2b of its bytes)."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover
        Image = None
    if Image is not None and isinstance(frame, Image.Image):
        meta, data = ("pil", frame.size, frame.mode), frame.tobytes()
    elif isinstance(frame, np.ndarray):
        meta, data = ("np", frame.shape, str(frame.dtype)), np.ascontiguousarray(frame).tobytes()
    elif isinstance(frame, torch.Tensor):
        t = frame.detach().cpu().contiguous()
        meta, data = ("pt", tuple(t.shape), str(t.dtype)), t.reshape(-1).view(torch.uint8).numpy().tobytes()
    else:
        raise ValueError(f"frame: expected a PIL image, numpy array or torch tensor, got {type(frame).__name__}")
    return (*meta, hashlib.blake2b(data, digest_size=16).hexdigest())


def feature_context(config, vae) -> tuple:
    """What a frame's features depend on besides the frame: the VAE (identity, dtype, device, scale / shift)
    and the sizes / resampling of :func:`~vega_hf.models.vega.image_processing.preprocess_frames`."""
    vae_cfg = vae.config
    return (id(vae), str(vae.dtype), str(vae.device), vae_cfg.scaling_factor, getattr(vae_cfg, "shift_factor", None),
            config.vae_image_max_size, config.vae_stride,
            config.vit_image_max_size, config.vision_config.patch_size, config.image_resample, config.vit_input)


class FrameFeatureCache:
    """LRU of ``key -> (latent (C, h, w) float32 CPU, ViT pixels (3, H, W) float32 CPU)``.

    Args:
        max_frames: the most frames held; the least recently used is evicted first.
        key: optional ``frame -> hashable`` (a caller's frame id, e.g. a sensor timestamp); ``None`` for a
            frame falls back to the content digest.
    """

    def __init__(self, max_frames: int = 16, key=None):
        if int(max_frames) < 1:
            raise ValueError(f"max_frames: expected at least 1, got {max_frames}")
        self.max_frames, self.key = int(max_frames), key
        self._entries: OrderedDict = OrderedDict()
        self.hits = self.misses = 0
        self.single = SingleFramePolicy()  # whether a lone miss may be encoded alone (exactly)

    def __len__(self) -> int:
        return len(self._entries)

    def clear(self) -> None:
        self._entries.clear()

    def frame_key(self, frame, context: tuple) -> tuple:
        given = self.key(frame) if self.key is not None else None
        return (context, ("id", given) if given is not None else frame_digest(frame))

    def get(self, key):
        item = self._entries.get(key)
        if item is not None:
            self._entries.move_to_end(key)
        return item

    def put(self, key, latent: torch.Tensor, vit: torch.Tensor) -> None:
        self._entries[key] = (latent, vit)
        self._entries.move_to_end(key)
        while len(self._entries) > self.max_frames:
            self._entries.popitem(last=False)


def encode_missing(vae, config, frames: list, context: tuple,
                   single: SingleFramePolicy) -> tuple[torch.Tensor, torch.Tensor]:
    """M >= 1 frames -> (latents (M, C, h, w), ViT pixels (M, 3, H, W)), float32 CPU, encoded in pairs; a lone
    (or odd last) frame goes through ``single`` (alone when that is exact for ``context``, else twice in a pair;
    the first lone frame of a context is encoded both ways, the one check)."""
    vae_px, vit_px = preprocess_frames(frames, config)
    with torch.no_grad():  # a cached latent must not hold an autograd graph
        px = vae_px.to(vae.device)
        lat = encode_in_pairs(vae, px, single, context)
    return lat.float().cpu(), vit_px


def encode_history_cached(cache: FrameFeatureCache, config, vae, scenes: list) -> tuple[torch.Tensor, torch.Tensor]:
    """B lists of K frames -> (latents (B, K, C, h, w), ViT pixels (B, K, 3, H, W)) of the posterior mean, as
    ``VegaPipeline.encode_history`` gives them; only frames not in ``cache`` are resized and encoded."""
    context = feature_context(config, vae)
    keys = [[cache.frame_key(f, context) for f in frames] for frames in scenes]
    found, missing = {}, {}
    for frames, scene_keys in zip(scenes, keys):
        for frame, key in zip(frames, scene_keys):
            if key in found or key in missing:  # a frame repeated within the call is encoded once
                continue
            item = cache.get(key)
            if item is None:
                missing[key] = frame
            else:
                found[key] = item
    cache.hits, cache.misses = cache.hits + len(found), cache.misses + len(missing)
    if missing:
        lat, vit = encode_missing(vae, config, list(missing.values()), context, cache.single)
        for i, key in enumerate(missing):
            found[key] = (lat[i].clone(), vit[i].clone())  # clones: an entry must not pin the whole batch
            cache.put(key, *found[key])
    latents = torch.stack([torch.stack([found[k][0] for k in scene_keys]) for scene_keys in keys])
    pixels = torch.stack([torch.stack([found[k][1] for k in scene_keys]) for scene_keys in keys])
    return latents, pixels


class FrameCacheMixin:
    """``enable_frame_cache`` / ``disable_frame_cache`` for :class:`~.pipeline_vega.VegaPipeline`.

    Off by default: a one-shot call (``vega-hf plan``, a training-time evaluation) gains nothing from it, and
    a cache holds memory and, keyed by content, hashes every frame; a caller planning along a log turns it on.
    It is an attribute set by a method rather than a constructor argument so that the saved folder format
    (model_index.json) and ``from_pretrained`` are unchanged. Never used with ``sample_history_latents=True``
    (a sampled latent is not a function of the frame alone).
    """

    frame_cache: FrameFeatureCache | None = None

    def enable_frame_cache(self, max_frames: int = 16, key=None) -> FrameFeatureCache:
        """Reuse the VAE latents and ViT pixels of the last ``max_frames`` frames (see :class:`FrameFeatureCache`
        for ``key``); returns the (new, empty) cache."""
        self.frame_cache = FrameFeatureCache(max_frames, key)
        return self.frame_cache

    def disable_frame_cache(self) -> None:
        self.frame_cache = None
