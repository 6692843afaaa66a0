"""``InstructScene``: the NAVSIM scenes of a split as examples of the shared schema (a datasets builder).

    from vega_hf.data.instructscene import InstructScene
    b = InstructScene(config_name="navtest", data_dir="/data/openscene", annotations=["navtest_vlm.jsonl"],
                      instruction_source="vlm", cache_dir="...")
    b.download_and_prepare(); ds = b.as_dataset("test")           # or b.as_streaming_dataset("test")

Configs: ``navtrain`` / ``navtest`` / ``navmini`` (the NAVSIM scene filters over the ``trainval`` / ``test`` /
``mini`` logs; the filter YAML is ``scene_filter=`` or ``<data_dir>/scene_filters/<name>.yaml``) and
``custom`` (any OpenScene data split ``split=`` with a token list ``scene_filter=``). One split per config:
navtrain -> ``train``, navtest -> ``test``, navmini -> ``mini``.

Instruction sources (``instruction_source``): ``rule_based`` (the annotation file's, else computed on the fly
with the shared annotator), ``vlm`` (annotation files only; scenes without one are skipped and counted),
``default``, ``mixture``: one source per scene drawn with ``mixture`` probabilities (default the release's
0.8 rule_based / 0.2 default) among the sources that scene has, or ``annotation``: the instruction the
annotation file holds, with its recorded source (first of vlm, sim, rule_based, default; e.g. the sim's own
instructions of a tree written by ``vega-hf sim export-navsim``). Draws are seeded per token, so the same
scene gets the same instruction whatever the order, sharding or streaming.

Images: CAM_F0 of frames 0..3 (history) and 4..11 (future; index 7 of ``future_images`` is the +4 s target),
resized with antialiased bicubic to ``image_size`` (default 256 x 144, the model's VAE input, so a split stays
small; 1920 x 1080 sources) and stored as JPEG (``jpeg_quality``); a source already at that size is stored
byte for byte. Sources must be JPEG or PNG of at most 8192 x 8192 pixels and are decoded in full before anything
is stored: a corrupt, truncated or oversized one raises ValueError naming the file and the scene token. The
intrinsic matrix is scaled to the stored size: ``K' = diag(w'/w, h'/h, 1) K``. The camera pose is sensor->ego,
composed from OpenScene's sensor->lidar and lidar->ego (see :func:`vega_hf.data.navsim.camera_calibration`).
``intent`` and ``geometry`` are "" for NAVSIM scenes.
"""

from __future__ import annotations

import io
import logging
from dataclasses import dataclass
from pathlib import Path

import datasets
import numpy as np
from PIL import Image, UnidentifiedImageError

from vega_hf.data import instructions
from vega_hf.data.annotations import AnnotationRecord, read_annotations, token_seed
from vega_hf.data.navsim import BUILDER_CAMERA_FRAMES, MAX_FRAME_GAP_S, NavsimReader, NavsimScene, split_paths
from vega_hf.data.schema import NUM_FUTURE_IMAGES, NUM_HISTORY, example_features

logger = logging.getLogger(__name__)

RELEASE_MIXTURE = {"rule_based": 0.8, "default": 0.2}
SOURCES = ("rule_based", "vlm", "default")  # the sources a mixture can draw from
RECORDED_ORDER = ("vlm", "sim", "rule_based", "default")  # instruction_source="annotation" takes the first held
DEFAULT_IMAGE_SIZE = (256, 144)
IMAGE_FORMATS = ("JPEG", "PNG")  # what a CAM_F0 source may be (OpenScene: JPEG)
MAX_SOURCE_PIXELS = 8192 * 8192  # a camera frame larger than this is refused unread (OpenScene: 1920 x 1080)
HF_SPLIT = {"navtrain": "train", "trainval": "train", "navtest": "test", "test": "test", "navmini": "mini",
            "mini": "mini"}


@dataclass
class InstructSceneConfig(datasets.BuilderConfig):
    """Builder options (see the module docstring). Paths may be str or Path."""

    split: str = "navtest"
    scene_filter: str | None = None
    annotations: tuple | list | str | None = None
    instruction_source: str = "mixture"
    mixture: dict | None = None
    image_size: tuple = DEFAULT_IMAGE_SIZE
    jpeg_quality: int = 95
    seed: int = 0
    max_gap_s: float = MAX_FRAME_GAP_S

    def validate(self) -> None:
        allowed = SOURCES + ("mixture", "annotation")
        if self.instruction_source not in allowed:
            raise ValueError(f"instruction_source must be one of {allowed}, got {self.instruction_source!r}")
        mix = self.mixture_weights()
        if set(mix) - set(SOURCES) or min(mix.values()) < 0 or sum(mix.values()) <= 0:
            raise ValueError(f"mixture must map sources {SOURCES} to non-negative weights with a positive sum, got {mix}")
        w, h = self.image_size
        if int(w) < 8 or int(h) < 8:
            raise ValueError(f"image_size must be (width, height) >= 8, got {self.image_size}")
        if not 1 <= int(self.jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {self.jpeg_quality}")

    def mixture_weights(self) -> dict[str, float]:
        return dict(RELEASE_MIXTURE if self.mixture is None else self.mixture)

    def annotation_paths(self) -> list[str]:
        a = self.annotations
        return [] if a is None else [str(a)] if isinstance(a, (str, Path)) else [str(p) for p in a]


# -- scene -> example -------------------------------------------------------------------------------------------


def _open_image(path, data: bytes) -> Image.Image:
    """The image in ``data`` (JPEG or PNG), header read, with its pixel count checked before anything is decoded."""
    try:
        img = Image.open(io.BytesIO(data), formats=IMAGE_FORMATS)  # no other plugin (EPS would run Ghostscript)
    except UnidentifiedImageError:
        raise ValueError(f"image {str(path)!r} is not a {' or '.join(IMAGE_FORMATS)} file") from None
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise ValueError(f"image {str(path)!r} cannot be read as {' or '.join(IMAGE_FORMATS)}: {exc}") from None
    w, h = img.size
    if w * h > MAX_SOURCE_PIXELS:
        raise ValueError(f"image {str(path)!r} claims {w} x {h} pixels, more than the {MAX_SOURCE_PIXELS} a camera "
                         "frame may have (a decompression bomb, or a corrupt header)")
    return img


def _encode_image(path, size: tuple[int, int], quality: int) -> tuple[dict, tuple[int, int]]:
    """({"bytes", "path"} for datasets.Image, source (width, height)); same-size JPEGs pass through as bytes.

    Every source is decoded in full first, so a truncated or corrupt file raises ValueError naming it here
    instead of being stored and failing when the dataset is read.
    """
    data = Path(path).read_bytes()
    img = _open_image(path, data)
    src = img.size
    try:
        if src == size and img.format == "JPEG":
            img.load()
            return {"bytes": data, "path": None}, src
        if img.format == "JPEG":
            # Let libjpeg decode at 1/2, 1/4 or 1/8 scale while staying >= 2x the target: several times faster for
            # 1920 x 1080 -> 256 x 144, and the bicubic step below still sees more pixels than it outputs.
            img.draft("RGB", (2 * size[0], 2 * size[1]))
        buf = io.BytesIO()
        img.convert("RGB").resize(size, Image.BICUBIC).save(buf, format="JPEG", quality=quality)
    except (OSError, SyntaxError, ValueError) as exc:  # truncated or corrupt image data
        raise ValueError(f"image {str(path)!r} cannot be decoded ({img.format} {src[0]} x {src[1]}): {exc}") from None
    return {"bytes": buf.getvalue(), "path": None}, src


class _ImageCache:
    """Encoded frames of the last few scenes: with stride 1 each frame is in up to 12 consecutive scenes."""

    def __init__(self, size, quality, capacity: int = 32):
        self.size, self.quality, self.capacity, self._items = size, quality, capacity, {}

    def __call__(self, path):
        if path not in self._items:
            if len(self._items) >= self.capacity:
                self._items.pop(next(iter(self._items)))
            self._items[path] = _encode_image(path, self.size, self.quality)
        return self._items[path]


def scale_intrinsic(k: np.ndarray, src_size, dst_size) -> np.ndarray:
    """(3, 3) intrinsics for an image resized from ``src_size`` to ``dst_size`` (both (width, height))."""
    sx, sy = dst_size[0] / src_size[0], dst_size[1] / src_size[1]
    return np.diag([sx, sy, 1.0]) @ np.asarray(k, dtype=np.float64)


def plan_horizon(scene: NavsimScene) -> np.ndarray:
    """The scene's poses up to t0 + 4 s (history + ``PLAN_POSES`` = 8 future poses): what a plan covers and the
    metric labels, so stored labels and rule-based instructions never describe the log's 5th second."""
    return np.asarray(scene.poses)[: scene.current_index + 1 + instructions.PLAN_POSES]


def rule_based_instruction(scene: NavsimScene, seed: int = 0) -> tuple[dict, str]:
    """(labels dict, rendered instruction) of a scene with the shared annotator; the text is seeded per token."""
    labels = instructions.classify_trajectory(plan_horizon(scene), scene.ego_status()["velocity"])
    return labels.as_dict(), instructions.render_instruction(labels, np.random.default_rng(token_seed(scene.token, seed)))


def choose_instruction(scene: NavsimScene, record: AnnotationRecord | None, source: str, mixture: dict,
                       seed: int = 0) -> tuple[str, str] | None:
    """(instruction, source) for a scene, or None when the requested source has no text for it."""
    if source == "annotation":
        held = record.instructions if record is not None else {}
        name = next((s for s in RECORDED_ORDER if held.get(s)), None)
        return None if name is None else (held[name], name)
    available = dict(record.instructions) if record is not None else {}
    available.setdefault("rule_based", None)  # computable on the fly
    available["default"] = available.get("default") or instructions.DEFAULT_INSTRUCTION
    if source == "mixture":
        names = [s for s in SOURCES if mixture.get(s, 0) > 0 and (s in available)]
        if not names:
            return None
        p = np.array([mixture[s] for s in names], dtype=np.float64)
        rng = np.random.default_rng(token_seed(scene.token, seed + 1))  # +1: independent of the paraphrase draw
        source = names[int(rng.choice(len(names), p=p / p.sum()))]
    if source not in available:
        return None
    text = available[source]
    if text is None:  # rule_based without an annotation line
        text = rule_based_instruction(scene, seed)[1]
    return text, source


def scene_to_example(scene: NavsimScene, instruction: str, source: str, *, image_size=DEFAULT_IMAGE_SIZE,
                     jpeg_quality: int = 95, encode=None) -> dict:
    """One example of :func:`vega_hf.data.schema.example_features` from a scene read with frames 0..11.

    ``encode(path) -> (image dict, source size)`` may be given to share work between overlapping scenes.
    """
    size = (int(image_size[0]), int(image_size[1]))
    encode = encode or (lambda p: _encode_image(p, size, jpeg_quality))
    encoded = []
    for i in range(NUM_HISTORY + NUM_FUTURE_IMAGES):
        try:
            encoded.append(encode(scene.image_paths[i]))
        except ValueError as exc:
            raise ValueError(f"scene {scene.token} (log {scene.log_name}) frame {i} CAM_F0: {exc}") from None
    images = [img for img, _ in encoded]
    current_src = encoded[scene.current_index][1]  # the calibration is the current frame's
    cal = scene.camera_calibration()
    status = scene.ego_status()
    labels = instructions.classify_trajectory(plan_horizon(scene), status["velocity"]).as_dict()
    return {
        "token": scene.token,
        "scene_id": scene.log_name,
        "history_images": images[:NUM_HISTORY],
        "future_images": images[NUM_HISTORY:],
        "poses": scene.poses.astype(np.float64),
        "instruction": instruction,
        "instruction_source": source,
        "labels": labels,
        "intent": "",
        "ego_status": {"velocity": status["velocity"].astype(np.float32).tolist(),
                       "acceleration": status["acceleration"].astype(np.float32).tolist(),
                       "driving_command": status["driving_command"].astype(np.int8).tolist()},
        "camera": {"intrinsic": scale_intrinsic(cal["intrinsic"], current_src, size).astype(np.float32),
                   "sensor2ego_rotation": cal["sensor2ego_rotation"].astype(np.float32),
                   "sensor2ego_translation": cal["sensor2ego_translation"].astype(np.float32).tolist(),
                   "image_size": list(size)},
        "geometry": "",
    }


def iter_examples(config: InstructSceneConfig, log_paths=None, annotations: dict | None = None, stats_out=None):
    """(token, example) pairs of ``config`` over ``log_paths`` (default: the whole split).

    Skips are counted in the reader's :class:`~vega_hf.data.navsim.ScanStats` plus ``missing_instruction``;
    ``stats_out`` (a dict) receives them at the end, and they are logged.
    """
    config.validate()
    if config.data_dir is None:
        raise ValueError("InstructScene needs data_dir=<the OpenScene root holding navsim_logs/ and sensor_blobs/>")
    data_split, scene_filter = split_paths(config.data_dir, config.split, config.scene_filter)
    if config.name == "custom" and scene_filter is None:
        raise ValueError("the custom config needs scene_filter=<token file or scene-filter YAML>")
    reader = NavsimReader(config.data_dir, data_split, scene_filter, camera_frames=BUILDER_CAMERA_FRAMES,
                          max_gap_s=config.max_gap_s)
    if annotations is None:
        annotations = read_annotations(config.annotation_paths()) if config.annotation_paths() else {}
    mixture, missing = config.mixture_weights(), 0
    size = (int(config.image_size[0]), int(config.image_size[1]))
    cache = _ImageCache(size, int(config.jpeg_quality))
    scenes = reader.iter_scenes(None if log_paths is None else [Path(p) for p in log_paths])
    for scene in scenes:
        chosen = choose_instruction(scene, annotations.get(scene.token), config.instruction_source, mixture, config.seed)
        if chosen is None:
            missing += 1
            continue
        yield scene.token, scene_to_example(scene, *chosen, image_size=size, encode=cache)
    if missing:
        logger.warning("InstructScene %s: %d scenes skipped without a %r instruction", config.name, missing,
                       config.instruction_source)
    if stats_out is not None:
        stats_out.update(vars(reader.stats), missing_instruction=missing)


class InstructScene(datasets.GeneratorBasedBuilder):
    """NAVSIM scenes with instructions, in the schema of :mod:`vega_hf.data.schema` (see the module docstring)."""

    VERSION = datasets.Version("1.0.0")
    BUILDER_CONFIG_CLASS = InstructSceneConfig
    BUILDER_CONFIGS = [
        InstructSceneConfig(name="navtrain", split="navtrain", description="NAVSIM navtrain (trainval logs)"),
        InstructSceneConfig(name="navtest", split="navtest", description="NAVSIM navtest (test logs)"),
        InstructSceneConfig(name="navmini", split="navmini", description="NAVSIM navmini (mini logs)"),
        InstructSceneConfig(name="custom", split="test", description="any data split with a token list"),
    ]
    DEFAULT_CONFIG_NAME = "navtest"

    def _info(self) -> datasets.DatasetInfo:
        return datasets.DatasetInfo(description=__doc__.splitlines()[0], features=example_features(),
                                    homepage="https://github.com/autonomousvision/navsim")

    def _split_generators(self, dl_manager):
        self.config.validate()
        if self.config.data_dir is None:
            raise ValueError("InstructScene needs data_dir=<the OpenScene root holding navsim_logs/ and sensor_blobs/>")
        data_split, scene_filter = split_paths(self.config.data_dir, self.config.split, self.config.scene_filter)
        logs = [str(p) for p in NavsimReader(self.config.data_dir, data_split, scene_filter, camera_frames=()).log_paths()]
        # A list gen_kwarg lets datasets shard the logs over num_proc workers.
        return [datasets.SplitGenerator(name=HF_SPLIT.get(self.config.split, "train"), gen_kwargs={"log_paths": logs})]

    def _generate_examples(self, log_paths):
        yield from iter_examples(self.config, log_paths)
