"""Synthetic camera frames and the scenes the oracle records (deterministic, arithmetic only: no RNG streams).

A frame is a smooth sky / road picture with a few moving rectangles and a fine sinusoidal texture, so that
resampling (PIL bicubic vs. an antialiased float resize) changes the pixels measurably while PNG keeps the
fixture small. Sizes: "wide" 640x360 (16:9, the CAM_F0 ratio: VAE 256x144, ViT 224x126) and "odd" 300x200
(exercises the size rule's rounding: VAE 256x176, ViT 224x154 from the frame, 224x154 from the VAE image).
"""

from __future__ import annotations

import numpy as np
from PIL import Image

SCENES = {"wide": (640, 360), "odd": (300, 200)}
HISTORY = 4
FUTURE_INDEX = 11  # frame_paths[NUM_HISTORY_FRAMES - 1 + NUM_ACTIONS] in their training backend
INSTRUCTION = "Turn left at the next intersection, then keep to the lane."


def synthetic_frame(width: int, height: int, k: int) -> Image.Image:
    """Frame ``k`` of a scene (k = 0..3 history, 11 the future frame), RGB uint8."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    u, v = x / width, y / height
    img = np.zeros((height, width, 3))
    horizon = 0.45
    sky = v < horizon
    img[..., 0] = np.where(sky, 90 + 60 * v, 70 + 40 * v)
    img[..., 1] = np.where(sky, 140 + 50 * v, 75 + 35 * v)
    img[..., 2] = np.where(sky, 200 + 40 * u, 80 + 20 * u)
    # Road lane markings converging to the horizon; they move with k.
    road = (~sky) & (np.abs(u - 0.5) < 0.05 + 0.5 * (v - horizon))
    stripe = np.sin(2 * np.pi * (24 * np.clip(v - horizon, 0, None) ** 0.7 - 0.25 * k)) > 0.6
    img[road & stripe & (np.abs(u - 0.5) < 0.01 + 0.02 * (v - horizon))] = (235, 235, 220)
    for i, (cx, cy, w, h, col) in enumerate([(0.3, 0.6, 0.08, 0.1, (200, 40, 40)), (0.7, 0.55, 0.06, 0.08,
                                                                                   (40, 60, 190))]):
        cx = cx + (0.02 * k if i == 0 else -0.015 * k)
        box = (np.abs(u - cx) < w / 2) & (np.abs(v - cy) < h / 2)
        img[box] = col
    img += (12 * np.sin(2 * np.pi * x / 5.3) * np.cos(2 * np.pi * y / 3.7))[..., None]  # fine texture
    return Image.fromarray(np.clip(np.round(img), 0, 255).astype(np.uint8), mode="RGB")


def scene_frames(name: str, with_future: bool = False) -> list[Image.Image]:
    """The 4 history frames of a scene (+ the future frame at +4 s when ``with_future``)."""
    w, h = SCENES[name]
    ks = list(range(HISTORY)) + ([FUTURE_INDEX] if with_future else [])
    return [synthetic_frame(w, h, k) for k in ks]


def trajectory() -> np.ndarray:
    """12 absolute poses (x, y, heading) of their training sample: 4 history poses then 8 future ones, a
    gentle left turn at ~5 m / 0.5 s; their backend turns it into 3 past + 8 future normalised deltas."""
    t = np.arange(12, dtype=np.float64) - 3
    heading = 0.04 * np.clip(t, 0, None) ** 1.2
    x = np.cumsum(np.r_[0.0, 4.8 * np.cos(heading[:-1])]) - 3 * 4.8
    y = np.cumsum(np.r_[0.0, 4.8 * np.sin(heading[:-1])])
    return np.stack([x, y, heading], axis=1)
