"""Field-by-field checks of one OpenScene / NAVSIM log frame, so a malformed log fails naming the log, the
frame and the field (instead of a TypeError, or a NaN pose, further down).
"""

from __future__ import annotations

import numpy as np

CAMERA = "CAM_F0"

REQUIRED_FRAME_KEYS = ("token", "timestamp", "ego2global_translation", "ego2global_rotation", "roadblock_ids")


# Numeric fields the reader and the builder use: name -> (shape, what it holds). Checked in every frame where
# present (the first two always are), so a bad value is reported with its log and frame, not deep in a scan.
FRAME_ARRAYS = {
    "ego2global_translation": ((3,), "3 finite numbers (x, y, z)"),
    "ego2global_rotation": ((4,), "a non-zero quaternion of 4 finite numbers (w, x, y, z)"),
    "ego_dynamic_state": ((4,), "4 finite numbers (vx, vy, ax, ay)"),
    "driving_command": ((4,), "a one-hot of 4 numbers"),
    "lidar2ego": ((4, 4), "a 4 x 4 matrix of finite numbers"),
    "lidar2ego_translation": ((3,), "3 finite numbers (x, y, z)"),
    "lidar2ego_rotation": ((4,), "a non-zero quaternion of 4 finite numbers (w, x, y, z)"),
}

CAMERA_ARRAYS = {
    "sensor2lidar_rotation": ((3, 3), "a 3 x 3 matrix of finite numbers"),
    "sensor2lidar_translation": ((3,), "3 finite numbers (x, y, z)"),
    "cam_intrinsic": ((3, 3), "a 3 x 3 matrix of finite numbers"),
}


def _short(value, n: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= n else text[:n] + "..."


def _finite_array(value, shape: tuple) -> np.ndarray | None:
    """``value`` as a float64 array of ``shape`` with finite entries, or None when it is not one.

    Only real numbers count: strings (even "1.5"), None and mixed lists are not coerced.
    """
    if isinstance(value, (str, bytes)):
        return None
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):  # ragged nested lists
        return None
    if arr.dtype.kind not in "biuf" or arr.shape != shape:
        return None
    arr = arr.astype(np.float64)
    return arr if np.all(np.isfinite(arr)) else None


def _frame_problem(frame: dict) -> tuple[str, str, object] | None:
    """(field, what it must be, its value) of the first bad field of a frame, or None."""
    ts = frame["timestamp"]
    if not isinstance(ts, (int, np.integer)) or isinstance(ts, (bool, np.bool_)):
        return "timestamp", "an integer (microseconds)", ts
    rb = frame["roadblock_ids"]
    if not (isinstance(rb, (list, tuple)) or (isinstance(rb, np.ndarray) and rb.ndim == 1)):
        return "roadblock_ids", "a list of roadblock ids", rb
    for name, (shape, what) in FRAME_ARRAYS.items():
        value = frame.get(name)
        if value is None and name not in REQUIRED_FRAME_KEYS:
            continue  # optional and absent
        arr = _finite_array(value, shape)
        if arr is None or (name.endswith("_rotation") and not np.any(arr)):
            return name, what, value
    return _camera_problem(frame.get("cams"))


def _camera_problem(cams) -> tuple[str, str, object] | None:
    if cams is None:
        return None
    if not isinstance(cams, dict):
        return "cams", "a dict camera name -> entry", cams
    cam = cams.get(CAMERA)
    if cam is None:
        return None
    if not isinstance(cam, dict):
        return f"cams[{CAMERA!r}]", "a dict with data_path and the calibration", cam
    for name, (shape, what) in CAMERA_ARRAYS.items():
        if cam.get(name) is not None and _finite_array(cam[name], shape) is None:
            return f"cams[{CAMERA!r}][{name!r}]", what, cam[name]
    return None


def check_frame(frame: dict, index: int, log_path) -> None:
    """Raise ValueError naming the log, the frame index and the field when a field the reader uses is malformed.

    Checks: ``timestamp`` an integer; ``roadblock_ids`` a list; :data:`FRAME_ARRAYS` (translation, rotation,
    velocity / acceleration, driving command, lidar pose) and the CAM_F0 :data:`CAMERA_ARRAYS` finite numbers of
    the right shape where present; rotations non-zero.
    """
    problem = _frame_problem(frame)
    if problem is not None:
        name, what, value = problem
        raise ValueError(f"log {str(log_path)!r} frame {index} (token {_short(frame.get('token'), 40)}): field "
                         f"{name!r} must be {what}, got {_short(value)}")
