"""Image preparation shared by training and inference: resizing, VAE encode / decode and patches.

Conventions:
  * pixels fed to the model are float32 in [-1, 1], channels first (3, H, W);
  * images are resized with antialiased bicubic so the long side equals the max size and each side is a
    multiple of the stride (16 for the VAE: 8x downsampling x 2x2 patches; 14 for the ViT): 1920x1080 ->
    VAE 256x144, ViT 224x126 in the 7B preset;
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
