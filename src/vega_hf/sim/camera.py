"""The front camera: a pinhole with NAVSIM's calibration conventions.

``sensor2ego_rotation`` maps camera axes (x right, y down, z forward) to ego axes (x forward, y left,
z up); ``sensor2ego_translation`` is the camera centre in the ego frame (rear axle, metres). A point
``p_ego`` is seen at ``K @ R.T @ (p_ego - t)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Camera:
    intrinsic: np.ndarray  # (3, 3)
    sensor2ego_rotation: np.ndarray  # (3, 3)
    sensor2ego_translation: np.ndarray  # (3,)
    image_size: tuple[int, int]  # (width, height)

    @classmethod
    def from_config(cls, cfg) -> "Camera":
        w, h = cfg.image_width, cfg.image_height
        f = (w / 2) / np.tan(np.radians(cfg.fov_deg) / 2)
        k = np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])
        base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera axes -> ego axes
        p = np.radians(cfg.camera_pitch_deg)
        # Pitch down by p: rotate about the ego y axis (positive angle tilts +x towards -z).
        pitch = np.array([[np.cos(p), 0.0, np.sin(p)], [0.0, 1.0, 0.0], [-np.sin(p), 0.0, np.cos(p)]])
        return cls(k, pitch @ base, np.asarray(cfg.camera_position, dtype=np.float64), (w, h))

    def ego_to_camera(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) ego-frame points -> (..., 3) camera-frame points."""
        return (np.asarray(points, dtype=np.float64) - self.sensor2ego_translation) @ self.sensor2ego_rotation

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points with z > 0 -> (..., 2) pixel coordinates (u right, v down)."""
        k = self.intrinsic
        z = points_cam[..., 2]
        return np.stack([k[0, 0] * points_cam[..., 0] / z + k[0, 2], k[1, 1] * points_cam[..., 1] / z + k[1, 2]], -1)

    def horizon_row(self) -> float:
        """Image row of the horizon (a direction parallel to the ground)."""
        d = self.ego_to_camera(np.array([1e6, 0.0, self.sensor2ego_translation[2]]))
        return float(self.project(d)[1])

    def as_dict(self) -> dict:
        """The ``camera`` column of the example schema."""
        return {
            "intrinsic": self.intrinsic.astype(np.float32).tolist(),
            "sensor2ego_rotation": self.sensor2ego_rotation.astype(np.float32).tolist(),
            "sensor2ego_translation": self.sensor2ego_translation.astype(np.float32).tolist(),
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
        }
