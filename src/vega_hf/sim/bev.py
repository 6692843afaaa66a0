"""Bird's-eye raster of a scene (for plots and the preview): ego frame at t0, x forward = up.

Pixel of an ego-frame point (x, y): ``u = size / 2 - y / resolution``, ``v = 0.7 size - x / resolution``
(the ego sits in the lower part of the image so more of the road ahead is visible).
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from vega_hf.utils.geometry2d import oriented_box_corners
from vega_hf.sim.render import COLORS, VERGE
from vega_hf.sim.traffic import GREEN, RED, T0_INDEX, YELLOW

INTENT_COLORS = [(255, 60, 60), (60, 140, 255), (255, 200, 0), (0, 220, 120), (230, 80, 230), (255, 140, 0),
                 (0, 220, 230), (170, 255, 60), (255, 255, 255), (150, 110, 255), (255, 150, 180)]
LIGHT_COLORS = {GREEN: (40, 220, 80), YELLOW: (255, 200, 0), RED: (255, 40, 30)}


def intent_color(intent: str, intents) -> tuple[int, int, int]:
    from vega_hf.sim.config import INTENTS

    return INTENT_COLORS[INTENTS.index(intent) % len(INTENT_COLORS)] if intent in INTENTS else (255, 255, 255)


def render_bev(scene, intents, t_index: int = 3, size: int = 256, resolution: float = 0.4) -> Image.Image:
    """Areas, paint, objects at frame ``t_index``, the ego box at t0 and the futures of ``intents``."""
    if size < 16 or resolution <= 0:
        raise ValueError(f"size must be >= 16 and resolution > 0, got {size}, {resolution}")
    unknown = [i for i in intents if i not in scene.futures]
    if unknown:
        raise ValueError(f"intents must be feasible intents of the scene {scene.intents}, got {unknown}")
    origin = scene._internal["origin"]
    world = scene.world()
    signals = scene._internal["signals"]
    img = Image.new("RGB", (size, size), VERGE)
    draw = ImageDraw.Draw(img)
    c, s = np.cos(origin[2]), np.sin(origin[2])

    def px(points_global):
        p = np.asarray(points_global, dtype=np.float64)
        dx, dy = p[..., 0] - origin[0], p[..., 1] - origin[1]
        return _px(np.stack([c * dx + s * dy, -s * dx + c * dy], -1), size, resolution)

    for p in world.paint:
        if p.kind == "sidewalk":
            draw.polygon(px(p.polygon).ravel().tolist(), fill=COLORS["sidewalk"])
    for a in world.areas:
        draw.polygon(px(a.polygon).ravel().tolist(), fill=COLORS[a.area_type])
    for p in world.paint:
        if p.kind != "sidewalk":
            draw.polygon(px(p.polygon).ravel().tolist(), fill=COLORS[p.kind])
    t = (t_index - 3) * 0.5
    if signals is not None:
        for lane in world.lanes.values():
            if lane.is_connector and lane.signal is not None and lane.turn == "straight":
                col = LIGHT_COLORS[int(signals.state(lane.signal, t))]
                q = px(lane.centerline[:2, :2])
                draw.line(q.ravel().tolist(), fill=col, width=3)
    tracks = scene._internal["tracks"]
    k = T0_INDEX + 5 * (t_index - 3)
    for agent, pose in zip(tracks.agents, tracks.poses[:, k]):
        box = oriented_box_corners(pose, agent.size[0], agent.size[1])
        draw.polygon(px(box).ravel().tolist(), fill=agent.color, outline=(0, 0, 0))
    ep = scene.geometry.ego_parameters
    ego = oriented_box_corners(np.zeros(3), ep.front_length + ep.rear_length, ep.width, rear=ep.rear_length)
    draw.polygon(_px(ego, size, resolution).ravel().tolist(), fill=(255, 255, 255), outline=(0, 0, 0))
    hist = _px(scene.history_poses[:, :2], size, resolution)
    for q in hist:
        draw.ellipse([q[0] - 1.5, q[1] - 1.5, q[0] + 1.5, q[1] + 1.5], fill=(200, 200, 200))
    for intent in intents:
        fut = np.concatenate([np.zeros((1, 2)), scene.futures[intent][:, :2]])
        q = _px(fut, size, resolution)
        col = intent_color(intent, intents)
        draw.line(q.ravel().tolist(), fill=col, width=2)
        for p in q[1:]:
            draw.ellipse([p[0] - 2, p[1] - 2, p[0] + 2, p[1] + 2], fill=col)
    return img


def _px(xy, size, resolution):
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([size / 2 - xy[..., 1] / resolution, 0.7 * size - xy[..., 0] / resolution], -1)
