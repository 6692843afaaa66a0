"""A one-picture summary of a scene: the 4 history frames, the +4 s frame of every intent's expert future,
and a bird's-eye view with every intent's future drawn (colours match the captions)."""

from __future__ import annotations

from PIL import Image, ImageDraw

from vega_hf.sim.bev import intent_color


def preview_image(scene, bev_size: int = 440, columns: int = 4) -> Image.Image:
    """Compose the preview (PIL). Frames use the scene config's image size."""
    hist = scene.render_history()
    w, h = hist[0].size
    cap = 14  # caption height
    intents = scene.intents
    rows = 1 + (len(intents) + columns - 1) // columns
    left_w, left_h = columns * w, rows * (h + cap)
    bev = scene.bev(size=bev_size, resolution=100.0 / bev_size)
    canvas = Image.new("RGB", (left_w + bev_size + 8, max(left_h, bev_size + cap * (len(intents) + 2))), (24, 24, 28))
    draw = ImageDraw.Draw(canvas)
    for i, img in enumerate(hist):
        canvas.paste(img, (i * w, cap))
        draw.text((i * w + 3, 1), f"t = {-1.5 + 0.5 * i:+.1f} s", fill=(220, 220, 220))
    for j, intent in enumerate(intents):
        x, y = (j % columns) * w, (1 + j // columns) * (h + cap)
        canvas.paste(scene.render_front(11, intent=intent), (x, y + cap))
        draw.text((x + 3, y + 1), f"{intent} (+4 s)", fill=intent_color(intent, intents))
    bx = left_w + 8
    canvas.paste(bev, (bx, cap))
    draw.text((bx + 3, 1), f"BEV seed {scene.seed} ({scene.kind}, {scene.situation})", fill=(220, 220, 220))
    for j, intent in enumerate(intents):
        mark = "*" if intent == scene.default_intent else " "
        draw.text((bx + 3, bev_size + cap + 2 + j * cap), f"{mark} {intent}", fill=intent_color(intent, intents))
    return canvas


def save_preview(scene, path: str, **kwargs) -> str:
    """Write the preview PNG atomically (:func:`vega_hf.utils.visualisation.save_png`); returns ``path``."""
    from vega_hf.utils.visualisation import save_png  # lazy: visualisation imports vega_hf.sim

    save_png(preview_image(scene, **kwargs), path)
    return path
