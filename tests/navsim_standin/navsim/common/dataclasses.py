"""STAND-IN of the ``navsim.common.dataclasses`` types the adapter touches (tests/navsim_standin/README.md)."""

from dataclasses import dataclass, field
from typing import List, Optional, Union

import numpy as np

from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling


@dataclass
class Camera:
    image: Optional[np.ndarray] = None  # H x W x 3 uint8


@dataclass
class Cameras:
    cam_f0: Camera = field(default_factory=Camera)


@dataclass
class EgoStatus:
    ego_pose: np.ndarray  # (x, y, heading) relative to the current frame
    ego_velocity: np.ndarray
    ego_acceleration: np.ndarray
    driving_command: np.ndarray
    in_global_frame: bool = False


@dataclass
class AgentInput:
    ego_statuses: List[EgoStatus]
    cameras: List[Cameras]
    lidars: list = field(default_factory=list)


@dataclass
class Trajectory:
    poses: np.ndarray  # (8, 3)
    trajectory_sampling: TrajectorySampling = field(
        default_factory=lambda: TrajectorySampling(time_horizon=4, interval_length=0.5))


@dataclass
class SensorConfig:
    cam_f0: Union[bool, List[int]] = False
    cam_l0: Union[bool, List[int]] = False
    cam_l1: Union[bool, List[int]] = False
    cam_l2: Union[bool, List[int]] = False
    cam_r0: Union[bool, List[int]] = False
    cam_r1: Union[bool, List[int]] = False
    cam_r2: Union[bool, List[int]] = False
    cam_b0: Union[bool, List[int]] = False
    lidar_pc: Union[bool, List[int]] = False


@dataclass
class SceneMetadata:
    log_name: str
    scene_token: str
    map_name: str
    initial_token: str
    num_history_frames: int = 4
    num_future_frames: int = 10


@dataclass
class Scene:
    scene_metadata: SceneMetadata
