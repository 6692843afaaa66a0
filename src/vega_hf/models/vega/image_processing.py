"""Image preparation shared by training and inference: resizing, VAE encode / decode and patches.

Conventions:
  * pixels fed to the model are float32 in [-1, 1], channels first (3, H, W);
  * resampling follows ``config.image_resample``:
    ``"pil_bicubic"`` (the authors' release): PIL BICUBIC on uint8 images, sizes by the release's
    MaxLongEdgeMinShortEdgeResize rule (:func:`release_size`: min short edge max / 2, no upscaling beyond
    that, max-pixels cap, each side a multiple of the stride); ``"torch_bicubic_antialias"`` (vega-hf 0.1):
    antialiased float bicubic, long side = max size (:func:`fit_size`). Both give 1920x1080 -> VAE 256x144,
    ViT 224x126 in the 7B preset; stride 16 for the VAE (8x downsampling x 2x2 patches), 14 for the ViT;
  * ``config.vit_input``: ``"vae_image"`` (release inference) resizes the ViT input from the VAE-size image,
    ``"frame"`` from the full frame (the release's training path; training always does this);
  * patches are flattened (row-in-patch, col-in-patch, channel), as BAGEL's patchify does for both the ViT
    pixels and the VAE latents.
"""

from __future__ import annotations

import numpy as np
import torch

from .configuration_vega import VegaConfig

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


# The release's ImageTransform(256, 128, 16) / (224, 112, 14): min short edge = max / 2; its max_pixels default.
RELEASE_MAX_PIXELS = 14 * 14 * 9 * 1024


def release_size(width: int, height: int, max_size: int, stride: int, min_size: int | None = None,
                 max_pixels: int = RELEASE_MAX_PIXELS) -> tuple[int, int]:
    """(width, height) by the release's MaxLongEdgeMinShortEdgeResize: scale = max(min(max / long, 1),
    min_size / short), each side ``round(side * scale)`` then snapped to the nearest multiple of ``stride``
    (at least one); then the max-pixels and max-long-edge caps re-scale the snapped size. Python's ``round``
    (half to even), as the release. ``min_size`` defaults to ``max_size // 2`` (the release's choice)."""
    min_size = max_size // 2 if min_size is None else min_size
    snap = lambda v: max(stride, int(round(v / stride) * stride))  # noqa: E731
    apply = lambda w, h, s: (snap(round(w * s)), snap(round(h * s)))  # noqa: E731
    scale = max(min(max_size / max(width, height), 1.0), min_size / min(width, height))
    w, h = apply(width, height, scale)
    if w * h > max_pixels:
        w, h = apply(w, h, max_pixels / (w * h))
    if max(w, h) > max_size:
        w, h = apply(w, h, max_size / max(w, h))
    return w, h


def _limits(config: VegaConfig, target: str) -> tuple[int, int]:
    """(max size, stride) of the ``target`` "vae" or "vit" input."""
    if target == "vae":
        return config.vae_image_max_size, config.vae_stride
    if target == "vit":
        return config.vit_image_max_size, config.vision_config.patch_size
    raise ValueError(f"target must be 'vae' or 'vit', got {target!r}")


def target_size(config: VegaConfig, width: int, height: int, target: str) -> tuple[int, int]:
    """(width, height) a (width, height) image is resized to for ``target`` "vae" or "vit" under
    ``config.image_resample``."""
    max_size, stride = _limits(config, target)
    if config.image_resample == "pil_bicubic":
        return release_size(width, height, max_size, stride)
    return fit_size(width, height, max_size, stride)


def vae_input_size(config: VegaConfig, width: int, height: int) -> tuple[int, int]:
    """(width, height) of the VAE input of a (width, height) frame (the future image has this size too)."""
    return target_size(config, width, height, "vae")


def to_uint8_image(image) -> np.ndarray:
    """Any image accepted by :func:`to_float_image` -> (H, W, 3) uint8 (a float tensor in [0, 1] is rounded
    to the nearest of the 256 levels, what saving it as an 8-bit image would do)."""
    if isinstance(image, np.ndarray) and image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8:
        return image
    if getattr(image, "mode", None) == "RGB" and hasattr(image, "getpixel"):  # a PIL RGB image: its own bytes
        return np.asarray(image)
    if isinstance(image, torch.Tensor) and image.dtype == torch.uint8 and image.ndim == 3 and image.shape[0] == 3:
        return image.permute(1, 2, 0).contiguous().numpy()
    x = to_float_image(image)
    return (x * 255.0).round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).contiguous().numpy()


def pil_resize(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) uint8 -> (height, width, 3) uint8 with PIL BICUBIC (what torchvision's resize does to a PIL
    image in the release; PIL filters with a support widened by the downscale factor, i.e. antialiased)."""
    from PIL import Image

    if image.shape[:2] == (height, width):  # PIL returns a copy for an unchanged size
        return image
    return np.asarray(Image.fromarray(image).resize((width, height), Image.BICUBIC))


def uint8_to_model(image: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float32 in [-1, 1]: ToTensor (/ 255) then Normalize(0.5, 0.5), as the release."""
    x = torch.from_numpy(np.array(image, copy=True)).permute(2, 0, 1).float().div(255.0)
    return (x - 0.5) / 0.5


def resize_frame(config: VegaConfig, image, target: str) -> torch.Tensor:
    """One image -> (3, h, w) model pixels in [-1, 1] for ``target`` "vae" or "vit", resized from ``image``
    itself under ``config.image_resample`` (training's path for both; inference's VAE input)."""
    if config.image_resample == "pil_bicubic":
        u8 = to_uint8_image(image)
        return uint8_to_model(pil_resize(u8, *target_size(config, u8.shape[1], u8.shape[0], target)))
    return resize_image(image, *_limits(config, target))


def preprocess_frames(images, config: VegaConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """K frames -> (VAE input pixels (K, 3, Hv, Wv), ViT pixels (K, 3, Ht, Wt)), both in [-1, 1], at inference.

    ``config.vit_input="vae_image"`` resizes the ViT input from the VAE-size image (uint8 under
    ``"pil_bicubic"``, as the release's inferencer; the [0, 1] float image otherwise), ``"frame"`` from the frame.
    """
    from_vae = config.vit_input == "vae_image"
    vae, vit = [], []
    for image in images:
        if config.image_resample == "pil_bicubic":
            u8 = to_uint8_image(image)
            vae_u8 = pil_resize(u8, *target_size(config, u8.shape[1], u8.shape[0], "vae"))
            src = vae_u8 if from_vae else u8
            vae.append(uint8_to_model(vae_u8))
            vit.append(uint8_to_model(pil_resize(src, *target_size(config, src.shape[1], src.shape[0], "vit"))))
        else:  # the vega-hf 0.1 path: decode each full-size frame once, resize it twice
            x = to_float_image(image)
            v = resize_image(x, *_limits(config, "vae"))
            vae.append(v)
            src = (v + 1.0) / 2.0 if from_vae else x
            vit.append(resize_image(src, *_limits(config, "vit")))
    return torch.stack(vae), torch.stack(vit)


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
