"""Writers for the OpenScene / NAVSIM on-disk format (the reader is :mod:`vega_hf.data.navsim`).

Used by ``vega-hf sim export-navsim`` (:mod:`vega_hf.data.navsim_export`) and by tests to build real-format
trees. A frame dict carries the key set of OpenScene's ``create_openscene_metadata.py`` (token, frame_idx,
timestamp, log_name, log_token, scene_name, scene_token, map_location, roadblock_ids, vehicle_name, can_bus,
lidar_path, lidar2ego_translation / _rotation, ego2global_translation / _rotation, ego_dynamic_state,
traffic_lights, driving_command, cams, sample_prev, sample_next, ego2global, lidar2ego, lidar2global, anns),
with numpy arrays where OpenScene has them. Every file is written atomically
(:func:`vega_hf.utils.io.atomic_write_bytes`).
"""

from __future__ import annotations

import hashlib
import io
import pickle
from pathlib import Path

import numpy as np

from ..utils.io import atomic_write_bytes  # re-exported: navsim_export and `vega-hf annotate` use it from here

CAMERAS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")


def hex_token(*parts) -> str:
    """A deterministic 16-hex-char token (OpenScene's token length) from any printable parts."""
    return hashlib.sha1("/".join(str(p) for p in parts).encode()).hexdigest()[:16]


def yaw_quaternion(yaw: float) -> np.ndarray:
    """(w, x, y, z) of a rotation by ``yaw`` radians about z."""
    return np.array([np.cos(yaw / 2.0), 0.0, 0.0, np.sin(yaw / 2.0)], dtype=np.float64)


def _quat_matrix(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _homogeneous(r, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, t
    return m


def make_camera(data_path: str, intrinsic, sensor2lidar_rotation, sensor2lidar_translation) -> dict:
    """One ``cams[...]`` entry (paths relative to ``sensor_blobs/<split>``)."""
    return {
        "data_path": data_path,
        "sensor2lidar_rotation": np.asarray(sensor2lidar_rotation, dtype=np.float64).reshape(3, 3),
        "sensor2lidar_translation": np.asarray(sensor2lidar_translation, dtype=np.float64).reshape(3),
        "cam_intrinsic": np.asarray(intrinsic, dtype=np.float64).reshape(3, 3),
        "distortion": np.zeros(5, dtype=np.float64),
    }


def make_frame(*, token: str, timestamp_us: int, log_name: str, pose, cams: dict, frame_idx: int = 0,
               z: float = 0.0, velocity=(0.0, 0.0), acceleration=(0.0, 0.0), driving_command=(0, 1, 0, 0),
               roadblock_ids=("rb0",), map_location: str = "sim", scene_token: str | None = None,
               lidar2ego_translation=(0.0, 0.0, 0.0), lidar2ego_rotation=(1.0, 0.0, 0.0, 0.0),
               anns: dict | None = None, vehicle_name: str = "sim") -> dict:
    """One OpenScene frame dict. ``pose`` is the global (x, y, heading) of the rear axle (float64)."""
    x, y, yaw = (float(v) for v in pose)
    q = yaw_quaternion(yaw)
    e2g_t = np.array([x, y, z], dtype=np.float64)
    l2e_t = np.asarray(lidar2ego_translation, dtype=np.float64)
    l2e_q = np.asarray(lidar2ego_rotation, dtype=np.float64)
    e2g, l2e = _homogeneous(_quat_matrix(q), e2g_t), _homogeneous(_quat_matrix(l2e_q), l2e_t)
    vx, vy = (float(v) for v in velocity)
    ax, ay = (float(v) for v in acceleration)
    can_bus = np.array([x, y, z, *q, ax, ay, 0.0, vx, vy, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=np.float64)
    if anns is None:
        anns = {"gt_boxes": np.zeros((0, 7)), "gt_names": np.array([], dtype="<U14"),
                "gt_velocity_3d": np.zeros((0, 3)), "instance_tokens": [], "track_tokens": []}
    return {
        "token": token, "frame_idx": int(frame_idx), "timestamp": int(timestamp_us), "log_name": log_name,
        "log_token": hex_token("log", log_name), "scene_name": f"log-{log_name}", "map_location": map_location,
        "scene_token": scene_token or hex_token("scene", log_name), "roadblock_ids": [str(r) for r in roadblock_ids],
        "vehicle_name": vehicle_name, "can_bus": can_bus, "lidar_path": f"{log_name}/MergedPointCloud/{token}.pcd",
        "lidar2ego_translation": l2e_t, "lidar2ego_rotation": list(l2e_q), "ego2global_translation": can_bus[:3],
        "ego2global_rotation": can_bus[3:7], "ego_dynamic_state": [vx, vy, ax, ay], "traffic_lights": [],
        "driving_command": np.asarray(driving_command, dtype=np.int64), "cams": cams, "sample_prev": None,
        "sample_next": None, "ego2global": e2g, "lidar2ego": l2e, "lidar2global": e2g @ l2e, "anns": anns,
    }


def link_frames(frames: list[dict]) -> list[dict]:
    """Fill ``sample_prev`` / ``sample_next`` with the neighbours' tokens (in place; returns ``frames``)."""
    for i, f in enumerate(frames):
        f["sample_prev"] = frames[i - 1]["token"] if i > 0 else None
        f["sample_next"] = frames[i + 1]["token"] if i + 1 < len(frames) else None
    return frames


def write_log(root, data_split: str, log_name: str, frames: list[dict]) -> Path:
    """``<root>/navsim_logs/<split>/<log_name>.pkl`` (protocol 4 pickle of the frame list)."""
    path = Path(root) / "navsim_logs" / data_split / f"{log_name}.pkl"
    atomic_write_bytes(path, pickle.dumps(frames, protocol=4))
    return path


def write_jpeg(root, data_split: str, data_path: str, image, quality: int = 95, subsampling: int = 0) -> Path:
    """``<root>/sensor_blobs/<split>/<data_path>`` from a PIL image or (H, W, 3) uint8 array.

    ``subsampling=0`` keeps full-resolution colour (4:4:4): small sim frames lose about half as much to JPEG.
    """
    from PIL import Image

    if not isinstance(image, Image.Image):
        image = Image.fromarray(np.asarray(image, dtype=np.uint8))
    buf = io.BytesIO()
    image.convert("RGB").save(buf, format="JPEG", quality=quality, subsampling=subsampling)
    path = Path(root) / "sensor_blobs" / data_split / data_path
    atomic_write_bytes(path, buf.getvalue())
    return path


def write_scene_filter(path, tokens, log_names=None, *, frame_interval: int | None = 1, num_history_frames: int = 4,
                       num_future_frames: int = 10, has_route: bool = True) -> Path:
    """A NAVSIM scene-filter YAML (the devkit's ``scene_filter/<name>.yaml`` layout, tokens quoted)."""
    lines = ["_target_: navsim.common.dataclasses.SceneFilter", "_convert_: 'all'", "",
             f"num_history_frames: {num_history_frames}", f"num_future_frames: {num_future_frames}",
             f"frame_interval: {'null' if frame_interval is None else frame_interval}",
             f"has_route: {'true' if has_route else 'false'}", "", "max_scenes: null"]
    lines.append("log_names:" if log_names else "log_names: null")
    lines += [f'  - "{n}"' for n in (log_names or [])]
    lines += ["", "tokens:" if len(tokens) else "tokens: []"] + [f' - "{t}"' for t in tokens]
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
    return Path(path)
