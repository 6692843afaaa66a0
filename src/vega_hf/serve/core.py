"""What the web demo does, without the web: scene inputs, checks, planning, scoring and pictures.

Nothing here imports gradio, so it is tested directly. A scene comes either from InstructScene-Sim (by seed:
four rendered frames, the ego's past poses, the camera and the geometry, so plans get a bird's-eye view and PDM
scores) or from four uploaded front frames, oldest first, with the ego's past poses typed in (no geometry:
plans are drawn on the front view with the sim's camera model and on an empty bird's-eye grid, unscored).

Conventions: plans are (8, 3) poses (x forward, y left, heading; metres, radians) in the ego frame at t0,
0.5 s apart, as :class:`~vega_hf.pipelines.vega.VegaPipeline` returns them. Every check raises
:class:`DemoInputError` with a sentence the page shows as is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, UnidentifiedImageError

# CPU-friendly defaults for the demo: the folder's 20 action grid points (10 made visibly worse plans of the
# embedded model) and 12 image grid points instead of the paper's 50 (the image loop is the slow part on a
# CPU); the page says so and offers sliders.
DEMO_STEPS, DEMO_IMAGE_STEPS = 20, 12
MAX_UPLOAD_BYTES = 20 * 2**20
MAX_UPLOAD_SIDE = 4096  # pixels per side; a 10k x 10k upload is refused before it is decoded
MAX_INSTRUCTION_CHARS = 400
MAX_COMPARE = 6
DISPLAY_SCALE = 2  # the front view is drawn at 2x the sim frame (256 x 144 -> 512 x 288)
CHOSEN_COLOR, OTHER_COLOR = (255, 60, 60), (150, 200, 255)
STRAIGHT_10MS = "-15 0 0  -10 0 0  -5 0 0  0 0 0"  # the default past poses of an upload: 10 m/s, straight


class DemoInputError(ValueError):
    """Bad input to the demo; its message is shown in the page."""


@dataclass
class SceneInput:
    """One scene to plan: 4 frames (oldest first) and what is known around them."""

    frames: list  # 4 PIL RGB images
    history_poses: np.ndarray | None  # (4, 3) ego frame at t0, oldest first (None: unknown)
    velocity: np.ndarray | None  # (2,) m/s at t0
    description: str
    scene: object | None = None  # the sim Scene (geometry, camera, BEV) or None for uploads
    suggestions: dict = field(default_factory=dict)  # instruction text -> sim intent ("" for the default)


def check_instruction(text) -> str:
    """The instruction, stripped; refused when empty or longer than the demo takes."""
    text = (text or "").strip()
    if not text:
        raise DemoInputError("Type an instruction (or pick a suggested one) before planning.")
    if len(text) > MAX_INSTRUCTION_CHARS:
        raise DemoInputError(f"The instruction is {len(text)} characters long; the demo takes at most "
                             f"{MAX_INSTRUCTION_CHARS}.")
    return text


def sim_scene(seed) -> SceneInput:
    """A held-out style InstructScene-Sim scene by seed, with its suggested instructions."""
    from ..data.instructions import DEFAULT_INSTRUCTION
    from ..sim.scene import generate_scene

    try:
        seed = int(seed)
    except (TypeError, ValueError):
        raise DemoInputError(f"The scene seed must be a whole number, got {seed!r}.") from None
    if not 0 <= seed < 2**31:
        raise DemoInputError(f"The scene seed must lie in 0 ... {2**31 - 1}, got {seed}.")
    scene = generate_scene(seed)
    suggestions = {r["instruction"]: r["intent"] for r in scene.to_examples(render=False, include_default=False)}
    suggestions[DEFAULT_INSTRUCTION] = ""
    return SceneInput(scene.render_history(), np.asarray(scene.history_poses, dtype=np.float64),
                      np.asarray(scene.ego_velocity, dtype=np.float64),
                      f"InstructScene-Sim seed {seed} ({scene.kind}, {scene.situation}); feasible: "
                      f"{', '.join(scene.intents)}", scene, suggestions)


def _file_path(item) -> Path:
    # gradio hands over paths (str) or objects with .path / .name (a temp file's full path), by version
    if isinstance(item, (str, Path)):
        return Path(item)
    for attr in ("path", "name"):
        if hasattr(item, attr) and isinstance(getattr(item, attr), str):
            return Path(getattr(item, attr))
    return Path(item)


def load_frame(item) -> Image.Image:
    """One uploaded frame -> PIL RGB, after checking its size, format and pixel count (before decoding)."""
    path = _file_path(item)
    name = path.name
    if not path.is_file():
        raise DemoInputError(f"The upload {name!r} did not arrive; upload it again.")
    if path.stat().st_size > MAX_UPLOAD_BYTES:
        raise DemoInputError(f"{name!r} is {path.stat().st_size / 2**20:.0f} MB; a frame may be at most "
                             f"{MAX_UPLOAD_BYTES // 2**20} MB.")
    try:
        img = Image.open(path, formats=["PNG", "JPEG", "WEBP"])
    except UnidentifiedImageError:
        raise DemoInputError(f"{name!r} is not a PNG, JPEG or WebP image.") from None
    except (OSError, Image.DecompressionBombError) as exc:
        raise DemoInputError(f"{name!r} cannot be read as an image ({exc}).") from None
    w, h = img.size
    if w > MAX_UPLOAD_SIDE or h > MAX_UPLOAD_SIDE:
        raise DemoInputError(f"{name!r} is {w} x {h} pixels; the demo takes frames of at most {MAX_UPLOAD_SIDE} x "
                             f"{MAX_UPLOAD_SIDE} (the model sees 256 x 144).")
    if w < 16 or h < 16:
        raise DemoInputError(f"{name!r} is {w} x {h} pixels; a frame needs at least 16 x 16.")
    try:
        return img.convert("RGB")
    except (OSError, ValueError) as exc:
        raise DemoInputError(f"{name!r} is damaged and cannot be decoded ({exc}).") from None


def parse_poses(text) -> np.ndarray:
    """12 numbers ``x y heading`` x 4 (oldest first, metres / radians, any one frame) -> (4, 3)."""
    parts = (text or "").replace(",", " ").split()
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise DemoInputError("Past poses must be 12 numbers: x y heading for each of the 4 frames, oldest first "
                             f"(e.g. {STRAIGHT_10MS} for 10 m/s straight ahead).") from None
    if len(values) != 12 or not all(math.isfinite(v) for v in values):
        raise DemoInputError(f"Past poses must be 12 finite numbers (x y heading x 4 frames), got {len(values)}.")
    poses = np.asarray(values, dtype=np.float64).reshape(4, 3)
    steps = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
    if steps.max() > 50:
        raise DemoInputError("Past poses move more than 50 m in 0.5 s; give metres, 0.5 s apart.")
    return poses


def upload_scene(files, poses_text) -> SceneInput:
    """Four uploaded frames (oldest first) and the ego's past poses as typed (blank: unknown, ``None``)."""
    from ..utils.poses import global_to_local

    files = [f for f in (files or []) if f is not None]
    if len(files) != 4:
        raise DemoInputError(f"Upload exactly 4 front-camera frames, oldest first (t = -1.5, -1.0, -0.5, 0 s); "
                             f"got {len(files)}.")
    frames = [load_frame(f) for f in files]
    if not (poses_text or "").strip():  # a model trained with droppable past actions plans without them
        return SceneInput(frames, None, None, f"4 uploaded frames ({frames[3].size[0]} x {frames[3].size[1]}), "
                                              "no past poses")
    poses = parse_poses(poses_text)
    local = global_to_local(poses, poses[3])  # into the ego frame at t0
    velocity = np.array([np.hypot(*(local[3, :2] - local[2, :2])) / 0.5, 0.0])
    return SceneInput(frames, local, velocity, f"4 uploaded frames ({frames[3].size[0]} x {frames[3].size[1]})")


# -- pictures ----------------------------------------------------------------------------------------------


def display_camera(scene_input: SceneInput):
    """The camera to draw plans with, at the display size: the sim scene's, else the sim's default model."""
    from ..sim.camera import Camera
    from ..sim.config import SimConfig

    cam = scene_input.scene.camera if scene_input.scene is not None else Camera.from_config(SimConfig())
    k = np.diag([DISPLAY_SCALE, DISPLAY_SCALE, 1.0]) @ cam.intrinsic
    w, h = cam.image_size
    return Camera(k, cam.sensor2ego_rotation, cam.sensor2ego_translation, (w * DISPLAY_SCALE, h * DISPLAY_SCALE))


def front_view(scene_input: SceneInput, plans, chosen: int | None, colors=None) -> Image.Image:
    """The t0 frame with every plan projected; the chosen one last, in red and thicker."""
    from ..utils.visualisation import draw_front

    cam = display_camera(scene_input)
    img = scene_input.frames[3].convert("RGB").resize(cam.image_size, Image.BICUBIC)
    plans = np.asarray(plans)
    others = [p for i, p in enumerate(plans) if i != chosen]
    if colors is not None:
        return draw_front(img, cam, plans, colors=colors, width=3)
    img = draw_front(img, cam, others, colors=[OTHER_COLOR], width=1) if others else img
    return draw_front(img, cam, plans[[chosen]], colors=[CHOSEN_COLOR], width=3) if chosen is not None else img


def bev_view(scene_input: SceneInput, plans, chosen: int | None, colors=None, size: int = 288,
             resolution: float = 0.25) -> Image.Image:
    """Bird's-eye view (scene raster when the geometry is known, else an empty 10 m grid) with the plans."""
    from ..sim.bev import _px
    from ..utils.visualisation import draw_bev

    if scene_input.scene is not None:
        base = scene_input.scene.bev(intents=[], size=size, resolution=resolution)
    else:
        base = Image.new("RGB", (size, size), (40, 40, 44))
        draw = ImageDraw.Draw(base)
        for d in range(-40, 80, 10):
            (u0, v0), (u1, v1) = _px(np.array([[d, -40.0], [d, 40.0]]), size, resolution)
            draw.line([u0, v0, u1, v1], fill=(70, 70, 76))
            (u0, v0), (u1, v1) = _px(np.array([[-40.0, d], [80.0, d]]), size, resolution)
            draw.line([u0, v0, u1, v1], fill=(70, 70, 76))
        ImageDraw.Draw(base).text((4, 4), "no map: 10 m grid", fill=(200, 200, 200))
    plans = np.asarray(plans)
    if colors is not None:
        return draw_bev(base, plans, resolution, colors=colors)
    others = [p for i, p in enumerate(plans) if i != chosen]
    img = draw_bev(base, others, resolution, colors=[OTHER_COLOR]) if others else base
    return draw_bev(img, plans[[chosen]], resolution, colors=[CHOSEN_COLOR]) if chosen is not None else img


def panel(images: list, caption: str, height: int = 200) -> Image.Image:
    """Images side by side at one height, with a caption line above (the comparison tab's cells)."""
    scaled = [im.convert("RGB").resize((max(1, im.size[0] * height // im.size[1]), height)) for im in images]
    out = Image.new("RGB", (sum(s.size[0] for s in scaled) + 4 * (len(scaled) - 1), height + 16), (24, 24, 28))
    x = 0
    for s in scaled:
        out.paste(s, (x, 16))
        x += s.size[0] + 4
    ImageDraw.Draw(out).text((3, 2), caption[:110], fill=(230, 230, 230))
    return out
