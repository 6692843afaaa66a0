"""Read OpenScene / NAVSIM logs and slice them into scenes exactly as the NAVSIM devkit does.

Layout (navsim.md section 1)::

    <root>/navsim_logs/<data_split>/<log_name>.pkl        a list of frame dicts at 2 Hz, in time order
    <root>/sensor_blobs/<data_split>/<log>/CAM_F0/<hash>.jpg

Slicing (NAVSIM ``filter_scenes``): a scene is ``num_history_frames + num_future_frames`` consecutive frames
(4 + 10), windows start every ``frame_interval`` frames (1 for navtrain / navtest; ``null`` in a scene-filter
YAML means "= the window length", as in NAVSIM), windows that run past the end of the log are dropped, windows
whose current frame (index 3) has no ``roadblock_ids`` are dropped, and the scene is named by the token of the
current frame. Two checks NAVSIM does not do are added, and counted in :class:`ScanStats` instead of crashing:
a gap of more than ``max_gap_s`` (0.55 s) between consecutive frames of a window (OpenScene dropped frames
there, so "frame k" would not be "k x 0.5 s"), and a missing CAM_F0 image for any frame the caller needs.
The filter itself and its YAML / token-file reader are in :mod:`vega_hf.data.navsim_filters`. Logs are read with
the restricted unpickler (:mod:`vega_hf.data.safe_pickle`) and every frame's fields the reader and the builder use
are checked as the log is read (:func:`check_frame`): a bad one raises ValueError naming the log, frame and field.

Conventions: poses are (x, y, heading) in float64, in the ego frame of the current frame (rear axle, x forward,
y left, heading CCW, see :mod:`vega_hf.utils.poses`); the heading of a frame is the yaw of ``ego2global_rotation``
(w, x, y, z) computed as pyquaternion's ``yaw_pitch_roll[0]`` (what NAVSIM uses).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vega_hf.data.navsim_checks import CAMERA, REQUIRED_FRAME_KEYS, check_frame
from vega_hf.data.navsim_filters import NUM_HISTORY_FRAMES, SceneFilter, load_scene_filter
from vega_hf.data.safe_pickle import load_pickle_file
from vega_hf.utils.poses import global_to_local

logger = logging.getLogger(__name__)

MAX_FRAME_GAP_S = 0.55
# Frames whose CAM_F0 image the dataset builder needs: history 0..3 and the 8 future frames 4..11.
BUILDER_CAMERA_FRAMES = tuple(range(12))

# NAVSIM train/test split name -> (OpenScene data split holding its logs and sensors, scene filter name).
SPLITS = {
    "navtrain": ("trainval", "navtrain"),
    "navtest": ("test", "navtest"),
    "navmini": ("mini", "navmini"),
    "trainval": ("trainval", None),
    "test": ("test", None),
    "mini": ("mini", None),
    "private_test_e2e": ("private_test_e2e", None),
    "warmup_test_e2e": ("mini", "warmup_test_e2e"),
}


# -- frame fields ----------------------------------------------------------------------------------------------


# -- frames -> poses, calibration, paths ---------------------------------------------------------------------


def quaternion_yaw(q) -> float:
    """Yaw of a (w, x, y, z) quaternion exactly as pyquaternion's ``yaw_pitch_roll[0]`` (NAVSIM's heading)."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0:
        raise ValueError(f"ego2global_rotation must be a non-zero quaternion (w, x, y, z), got {list(q)}")
    w, x, y, z = w / n, x / n, y / n, z / n
    return math.atan2(2.0 * (w * z - x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_matrix(q) -> np.ndarray:
    """(3, 3) rotation matrix of a (w, x, y, z) quaternion (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(np.asarray(q, dtype=np.float64))
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def global_poses(frames: list[dict]) -> np.ndarray:
    """(N, 3) float64 global (x, y, heading) of each frame."""
    out = np.empty((len(frames), 3), dtype=np.float64)
    for i, f in enumerate(frames):
        t = f["ego2global_translation"]
        out[i] = (float(t[0]), float(t[1]), quaternion_yaw(f["ego2global_rotation"]))
    return out


def lidar2ego(frame: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """(R (3, 3), t (3,)) of the lidar in the ego frame from ``lidar2ego`` (4x4) or ``lidar2ego_*``; None if absent."""
    if frame.get("lidar2ego") is not None:
        m = np.asarray(frame["lidar2ego"], dtype=np.float64)
        return m[:3, :3], m[:3, 3]
    if frame.get("lidar2ego_rotation") is not None and frame.get("lidar2ego_translation") is not None:
        return quaternion_matrix(frame["lidar2ego_rotation"]), np.asarray(frame["lidar2ego_translation"], np.float64)
    return None


def camera_calibration(frame: dict, camera: str = CAMERA) -> dict:
    """CAM_F0 calibration of one frame, mapped to the schema's ego-frame fields.

    OpenScene gives the camera pose in the lidar frame (``sensor2lidar_rotation`` (3, 3), ``..._translation``
    (3,)) and the lidar pose in the ego frame (``lidar2ego_*``); the schema wants sensor->ego, so
    ``R_se = R_le @ R_sl`` and ``t_se = R_le @ t_sl + t_le``. A log without ``lidar2ego_*`` is taken to have
    lidar = ego (``lidar_frame_assumed`` is then True). Intrinsics are for the file's own pixel size.

    Returns dict(intrinsic (3, 3), sensor2ego_rotation (3, 3), sensor2ego_translation (3,),
    lidar_frame_assumed: bool), float64.
    """
    cam = frame["cams"][camera]
    r_sl = np.asarray(cam["sensor2lidar_rotation"], dtype=np.float64).reshape(3, 3)
    t_sl = np.asarray(cam["sensor2lidar_translation"], dtype=np.float64).reshape(3)
    le = lidar2ego(frame)
    r_le, t_le = (np.eye(3), np.zeros(3)) if le is None else le
    return {
        "intrinsic": np.asarray(cam["cam_intrinsic"], dtype=np.float64).reshape(3, 3),
        "sensor2ego_rotation": r_le @ r_sl,
        "sensor2ego_translation": r_le @ t_sl + t_le,
        "lidar_frame_assumed": le is None,
    }


def resolve_sensor_path(blobs_root: str | os.PathLike, data_path) -> Path:
    """Absolute path of ``data_path`` (relative to ``sensor_blobs/<split>``), refusing anything outside it.

    Raises ValueError for a non-string, empty, absolute or escaping path (``../../etc/passwd``, or a symlink
    that resolves outside the blobs folder).
    """
    if not isinstance(data_path, str) or not data_path or "\x00" in data_path:
        raise ValueError(f"data_path must be a non-empty relative path string, got {data_path!r}")
    if os.path.isabs(data_path) or data_path.startswith(("/", "\\")):
        raise ValueError(f"data_path {data_path!r} is absolute; it must be relative to {str(blobs_root)!r}")
    root = os.path.realpath(blobs_root)
    resolved = os.path.realpath(os.path.join(root, data_path))
    if os.path.commonpath([root, resolved]) != root:
        raise ValueError(f"data_path {data_path!r} resolves to {resolved!r}, outside the sensor folder {root!r}")
    return Path(resolved)


# -- scenes ----------------------------------------------------------------------------------------------------


@dataclass
class ScanStats:
    """Counts of what a scan read, kept and skipped (skips are never silent: see :meth:`summary`)."""

    logs: int = 0
    frames: int = 0
    windows: int = 0
    too_short: int = 0  # window runs past the end of its log (NAVSIM drops these)
    no_route: int = 0  # current frame without roadblock_ids (NAVSIM drops these)
    not_in_filter: int = 0  # token not in the split's token list
    timestamp_gap: int = 0  # skipped: consecutive frames more than max_gap_s apart (or not increasing)
    missing_camera: int = 0  # skipped: a needed CAM_F0 entry or file is missing
    duplicate_token: int = 0  # skipped: token already produced by an earlier window
    kept: int = 0
    tokens_not_found: int = 0  # filter tokens that no window of the scanned logs produced

    def summary(self) -> str:
        return ", ".join(f"{f.name}={getattr(self, f.name)}" for f in dataclasses.fields(self))


@dataclass
class NavsimScene:
    """One 14-frame scene. ``poses`` (14, 3) float64 in the current ego frame; row 3 is (0, 0, 0)."""

    token: str
    log_name: str
    frames: list[dict] = field(repr=False)
    poses: np.ndarray
    timestamps: np.ndarray  # (14,) int64 microseconds
    image_paths: list[Path | None]  # CAM_F0 file of each frame (None where absent and not required)
    current_index: int = NUM_HISTORY_FRAMES - 1

    @property
    def current(self) -> dict:
        return self.frames[self.current_index]

    def ego_status(self) -> dict:
        """Current frame: velocity (2,), acceleration (2,) in the ego frame (m/s, m/s^2), driving_command (4,)."""
        dyn = self.current.get("ego_dynamic_state")
        cmd = self.current.get("driving_command")
        dyn = np.asarray([0.0] * 4 if dyn is None else dyn, dtype=np.float64)
        cmd = np.asarray([0, 0, 0, 1] if cmd is None else cmd, dtype=np.int64).reshape(-1)
        if cmd.shape != (4,):
            raise ValueError(f"driving_command of token {self.token} must be a one-hot of 4, got {cmd.tolist()}")
        return {"velocity": dyn[:2], "acceleration": dyn[2:4], "driving_command": cmd}

    def camera_calibration(self) -> dict:
        return camera_calibration(self.current)


class NavsimReader:
    """Iterate the scenes of one OpenScene data split under ``root``.

    Args:
        root: the OpenScene data root (holds ``navsim_logs/`` and ``sensor_blobs/``).
        data_split: folder name under ``navsim_logs`` / ``sensor_blobs`` (``trainval``, ``test``, ``mini``).
        scene_filter: a :class:`SceneFilter`, a path to a scene-filter YAML / token file, or None (all scenes,
            navtrain-style slicing).
        camera_frames: frame indices (0..13) whose CAM_F0 file must exist; scenes lacking one are skipped and
            counted. ``()`` checks none.
        max_gap_s: the largest allowed gap between consecutive frames of a scene.
    """

    def __init__(self, root, data_split: str, scene_filter=None, *, camera_frames: Iterable[int] = BUILDER_CAMERA_FRAMES,
                 max_gap_s: float = MAX_FRAME_GAP_S):
        self.root = Path(root)
        self.data_split = data_split
        self.logs_dir = self.root / "navsim_logs" / data_split
        self.blobs_dir = self.root / "sensor_blobs" / data_split
        if not self.logs_dir.is_dir():
            raise ValueError(f"navsim root {str(self.root)!r} has no log folder navsim_logs/{data_split}")
        if scene_filter is None:
            scene_filter = SceneFilter()
        elif not isinstance(scene_filter, SceneFilter):
            scene_filter = load_scene_filter(scene_filter)
        self.scene_filter = scene_filter
        self.camera_frames = tuple(sorted(set(int(i) for i in camera_frames)))
        if any(not 0 <= i < scene_filter.num_frames for i in self.camera_frames):
            raise ValueError(f"camera_frames must lie in [0, {scene_filter.num_frames}), got {self.camera_frames}")
        self.max_gap_s = float(max_gap_s)
        self.stats = ScanStats()

    def log_paths(self) -> list[Path]:
        """Sorted log pickles of the split, restricted to the filter's ``log_names`` when it has them."""
        paths = sorted(p for p in self.logs_dir.iterdir() if p.suffix == ".pkl")
        if self.scene_filter.log_names is not None:
            names = set(self.scene_filter.log_names)
            paths = [p for p in paths if p.stem in names]
        return paths

    def read_log(self, path) -> list[dict]:
        """The frames of one log pickle (safe unpickler), validated for the keys the reader uses."""
        frames = load_pickle_file(path)
        if not isinstance(frames, list) or not all(isinstance(f, dict) for f in frames):
            raise ValueError(f"log {str(path)!r} must hold a list of frame dicts, got {type(frames).__name__}")
        for i, f in enumerate(frames):
            missing = [k for k in REQUIRED_FRAME_KEYS if k not in f]
            if missing:
                raise ValueError(f"log {str(path)!r} frame {i} lacks the keys {missing}")
            check_frame(f, i, path)
        return frames

    def _camera_paths(self, frames: list[dict], log_path) -> list[Path | None]:
        # Resolved once per log frame (each frame is in up to 14 windows). Unsafe paths raise here.
        paths = []
        for i, f in enumerate(frames):
            cam = (f.get("cams") or {}).get(CAMERA) or {}
            rel = cam.get("data_path")
            if not rel:
                paths.append(None)
                continue
            try:
                p = resolve_sensor_path(self.blobs_dir, rel)
            except ValueError as exc:
                raise ValueError(f"log {str(log_path)!r} frame {i} (token {f.get('token')!r}): {exc}") from None
            paths.append(p if p.is_file() else None)
        return paths

    def iter_log(self, path, stats: ScanStats | None = None, seen: set | None = None,
                 emitted: set | None = None) -> Iterator[NavsimScene]:
        """Scenes of one log, in window order.

        Counts go to ``stats`` (default: ``self.stats``); ``seen`` collects the tokens that passed the NAVSIM
        filters, ``emitted`` the tokens already yielded (a repeated token is skipped and counted; NAVSIM would
        keep the last one, OpenScene tokens are unique in practice).
        """
        stats = self.stats if stats is None else stats
        seen = set() if seen is None else seen
        emitted = set() if emitted is None else emitted
        sf = self.scene_filter
        frames = self.read_log(path)
        stats.logs += 1
        stats.frames += len(frames)
        if not frames:
            return
        tokens = set(sf.tokens) if sf.tokens is not None else None
        gposes = global_poses(frames)
        stamps = np.asarray([int(f["timestamp"]) for f in frames], dtype=np.int64)
        cam_paths = None  # resolved lazily: a log whose windows are all filtered out needs no file checks
        cur = sf.num_history_frames - 1
        for start in range(0, len(frames), sf.stride):
            stats.windows += 1
            end = start + sf.num_frames
            if end > len(frames):
                stats.too_short += 1
                continue
            window = frames[start:end]
            if sf.has_route and len(window[cur]["roadblock_ids"]) == 0:
                stats.no_route += 1
                continue
            token = str(window[cur]["token"])
            if tokens is not None and token not in tokens:
                stats.not_in_filter += 1
                continue
            seen.add(token)
            dt = np.diff(stamps[start:end]) * 1e-6
            if np.any(dt <= 0) or np.any(dt > self.max_gap_s):
                stats.timestamp_gap += 1
                continue
            if cam_paths is None:
                cam_paths = self._camera_paths(frames, path)
            window_paths = cam_paths[start:end]
            if any(window_paths[i] is None for i in self.camera_frames):
                stats.missing_camera += 1
                continue
            if token in emitted:
                stats.duplicate_token += 1
                continue
            emitted.add(token)
            stats.kept += 1
            poses = global_to_local(gposes[start:end], gposes[start + cur])
            poses[cur] = 0.0  # exact zeros instead of 1e-12 round-off at the origin
            yield NavsimScene(token=token, log_name=str(window[cur].get("log_name", Path(path).stem)), frames=window,
                              poses=poses, timestamps=stamps[start:end].copy(), image_paths=list(window_paths),
                              current_index=cur)
            if sf.max_scenes is not None and stats.kept >= sf.max_scenes:
                return

    def iter_scenes(self, log_paths: Iterable[Path] | None = None) -> Iterator[NavsimScene]:
        """All scenes of ``log_paths`` (default: :meth:`log_paths`); resets and fills :attr:`stats`.

        A summary of the counts is logged at the end (warning level when anything was skipped).
        """
        self.stats = ScanStats()
        seen: set[str] = set()
        emitted: set[str] = set()
        for path in (self.log_paths() if log_paths is None else log_paths):
            yield from self.iter_log(path, self.stats, seen, emitted)
            if self.scene_filter.max_scenes is not None and self.stats.kept >= self.scene_filter.max_scenes:
                break
        else:
            if self.scene_filter.tokens is not None and log_paths is None:
                self.stats.tokens_not_found = len(set(self.scene_filter.tokens) - seen)
        skipped = self.stats.timestamp_gap + self.stats.missing_camera + self.stats.duplicate_token
        (logger.warning if skipped or self.stats.tokens_not_found else logger.info)(
            "NAVSIM %s scan: %s", self.data_split, self.stats.summary())

    def __iter__(self) -> Iterator[NavsimScene]:
        return self.iter_scenes()


def split_paths(root, split: str, scene_filter=None) -> tuple[str, SceneFilter | None]:
    """Resolve a split name to (data_split, scene filter).

    ``split`` is a NAVSIM split (``navtrain``, ``navtest``, ``navmini``) or an OpenScene data split. Without an
    explicit ``scene_filter`` the NAVSIM splits look for ``<root>/scene_filters/<name>.yaml`` (copy the devkit's
    ``navsim/planning/script/config/common/train_test_split/scene_filter/<name>.yaml`` there); an OpenScene data
    split without a filter gives every scene.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {sorted(SPLITS)}, got {split!r}")
    data_split, filter_name = SPLITS[split]
    if scene_filter is not None:
        return data_split, scene_filter if isinstance(scene_filter, SceneFilter) else load_scene_filter(scene_filter)
    if filter_name is None:
        return data_split, None
    default = Path(root) / "scene_filters" / f"{filter_name}.yaml"
    if not default.is_file():
        raise ValueError(f"split {split!r} is a NAVSIM scene filter: pass scene_filter=<{filter_name}.yaml from the "
                         f"NAVSIM devkit> or place it at {str(default)!r}")
    return data_split, load_scene_filter(default)
