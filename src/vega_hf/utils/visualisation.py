"""Pictures of plans: the front view with plans projected, the bird's-eye view with every plan, and the
generated future image next to the true one. Camera and BEV conventions are the sim's
(:mod:`vega_hf.sim.camera`, :mod:`vega_hf.sim.bev`): plans are (8, 3) poses in the ego frame at t0
(x forward, y left, metres), drawn on the ground plane (z = 0 at the rear axle).
"""

from __future__ import annotations

import os

import numpy as np
from PIL import Image, ImageDraw

from ..sim.bev import INTENT_COLORS
from ..sim.bev import _px as bev_pixels  # the BEV's ego-frame -> pixel map, shared so both agree
from ..sim.camera import Camera
from .io import atomic_open

PLAN_COLORS = INTENT_COLORS
BACKGROUND, TEXT = (24, 24, 28), (225, 225, 225)


def project_plan(camera: Camera, plan, samples: int = 4, near: float = 0.5) -> np.ndarray:
    """(8, 3) plan -> (M, 2) pixels of the ground path from the ego origin, densified ``samples`` x per step;
    points behind ``near`` metres in front of the camera are dropped."""
    xy = np.concatenate([np.zeros((1, 2)), np.asarray(plan, dtype=np.float64)[:, :2]])
    t = np.linspace(0, 1, samples, endpoint=False)
    dense = np.concatenate([a + t[:, None] * (b - a) for a, b in zip(xy[:-1], xy[1:])] + [xy[-1:]])
    pts = camera.ego_to_camera(np.concatenate([dense, np.zeros((len(dense), 1))], -1))
    pts = pts[pts[:, 2] > near]
    return camera.project(pts) if len(pts) else np.zeros((0, 2))


def draw_front(image: Image.Image, camera: Camera, plans, colors=PLAN_COLORS, width: int = 2) -> Image.Image:
    """A copy of ``image`` with every plan projected (polyline + a dot per 0.5 s step)."""
    out = image.convert("RGB").copy()
    draw = ImageDraw.Draw(out)
    for i, plan in enumerate(plans):
        col = tuple(colors[i % len(colors)])
        uv = project_plan(camera, plan)
        if len(uv) >= 2:
            draw.line(uv.ravel().tolist(), fill=col, width=width)
        for p in project_plan(camera, plan, samples=1)[1:]:
            draw.ellipse([p[0] - 2, p[1] - 2, p[0] + 2, p[1] + 2], fill=col)
    return out


def draw_bev(bev: Image.Image, plans, resolution: float, colors=PLAN_COLORS) -> Image.Image:
    """A copy of a BEV raster (``vega_hf.sim.bev.render_bev`` layout) with every plan drawn."""
    out = bev.convert("RGB").copy()
    draw = ImageDraw.Draw(out)
    size = out.size[0]
    for i, plan in enumerate(plans):
        col = tuple(colors[i % len(colors)])
        q = bev_pixels(np.concatenate([np.zeros((1, 2)), np.asarray(plan)[:, :2]]), size, resolution)
        draw.line(q.ravel().tolist(), fill=col, width=2)
        for p in q[1:]:
            draw.ellipse([p[0] - 2, p[1] - 2, p[0] + 2, p[1] + 2], fill=col)
    return out


def scene_panel(title: str, front: Image.Image, bev: Image.Image, captions: list[str], futures: list,
                colors=PLAN_COLORS, columns: int = 2) -> Image.Image:
    """One scene: [front view with plans | BEV with plans] on top, then a grid with one cell per plan: its
    caption (``captions[i]``: a string, or a list of up to 2 lines) over the generated future image and the
    true one (``futures[i] = (generated or None, true)``)."""
    w, h = front.size
    cap = 14
    bev = bev.resize((h * bev.size[0] // bev.size[1], h)) if bev.size[1] != h else bev
    fw, fh = w // 2, h // 2
    cell_w, cell_h = 2 * fw + 12, fh + 2 * cap + 4
    rows = (len(captions) + columns - 1) // columns
    width = max(w + bev.size[0] + 8, columns * cell_w)
    canvas = Image.new("RGB", (width, cap + h + 6 + rows * cell_h), BACKGROUND)
    draw = ImageDraw.Draw(canvas)
    draw.text((3, 1), title, fill=TEXT)
    canvas.paste(front, (0, cap))
    canvas.paste(bev, (w + 8, cap))
    draw.text((3, cap + h - 12), "front t0 + plans", fill=TEXT)
    top = cap + h + 6
    for i, (text, (gen, true)) in enumerate(zip(captions, futures)):
        x, y = (i % columns) * cell_w, top + (i // columns) * cell_h
        col = tuple(colors[i % len(colors)])
        lines = _wrap(text, cell_w // 6) if isinstance(text, str) else [_clip(t, cell_w // 6) for t in text]
        for j, line in enumerate(lines[:2]):
            draw.text((x + 3, y + j * 12), line, fill=col)
        if gen is not None:
            canvas.paste(gen.convert("RGB").resize((fw, fh)), (x, y + 2 * cap))
        canvas.paste(true.convert("RGB").resize((fw, fh)), (x + fw + 4, y + 2 * cap))
    return canvas


def _clip(text: str, width: int) -> str:
    return text if len(text) <= width else text[: width - 3] + "..."


def _wrap(text: str, width: int) -> list[str]:
    words, lines, line = text.split(), [], ""
    for word in words:
        if line and len(line) + 1 + len(word) > width:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}".strip()
    return lines + ([line] if line else [])


def stack_panels(panels: list, header: str | None = None) -> Image.Image:
    """Panels one under another (left-aligned), with an optional header line."""
    cap = 16 if header else 0
    width = max(p.size[0] for p in panels)
    canvas = Image.new("RGB", (width, cap + sum(p.size[1] + 8 for p in panels)), BACKGROUND)
    if header:
        ImageDraw.Draw(canvas).text((3, 2), header, fill=TEXT)
    y = cap
    for p in panels:
        canvas.paste(p, (0, y))
        y += p.size[1] + 8
    return canvas


def save_png(image: Image.Image, path) -> str:
    """Write ``image`` as PNG atomically (:func:`vega_hf.utils.io.atomic_open`)."""
    with atomic_open(path, "wb") as f:
        image.save(f, format="PNG", optimize=True)
    return os.fspath(path)
