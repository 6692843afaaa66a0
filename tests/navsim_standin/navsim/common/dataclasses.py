"""STAND-IN of the ``navsim.common.dataclasses`` types the adapter touches (tests/navsim_standin/README.md).

Types the adapter builds (``Trajectory``, ``SensorConfig``) match the devkit field for field; types it only reads
hold the fields it reads, each required or optional as in the devkit. ``SceneMetadata`` follows
``navsim.API_VERSION`` (v2 adds the synthetic-scene links). Checked by tests/test_navsim_standin_fixture.py.
"""

from dataclasses import dataclass, field

import numpy as np
from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

import navsim


@dataclass
class Camera:
    image: np.ndarray | None = None  # H x W x 3 uint8


@dataclass
class Cameras:
    cam_f0: Camera  # the devkit's seven other cameras are left out


@dataclass
class EgoStatus:
    ego_pose: np.ndarray  # (x, y, heading) relative to the current frame
    ego_velocity: np.ndarray
    ego_acceleration: np.ndarray
    driving_command: np.ndarray
    in_global_frame: bool = False


@dataclass
class AgentInput:
    ego_statuses: list[EgoStatus]
    cameras: list[Cameras]
    lidars: list


@dataclass
class Trajectory:
    poses: np.ndarray  # (num_poses, 3)
    trajectory_sampling: TrajectorySampling = field(
        default_factory=lambda: TrajectorySampling(time_horizon=4, interval_length=0.5))

    def __post_init__(self):  # the devkit refuses a wrong shape when the Trajectory is built
        assert self.poses.ndim == 2 and self.poses.shape[1] == 3, "poses must be (num_poses, 3)"
        assert self.poses.shape[0] == self.trajectory_sampling.num_poses, "poses and sampling disagree"


@dataclass
class SensorConfig:  # no defaults, as in the devkit: every sensor must be given
    cam_f0: bool | list[int]
    cam_l0: bool | list[int]
    cam_l1: bool | list[int]
    cam_l2: bool | list[int]
    cam_r0: bool | list[int]
    cam_r1: bool | list[int]
    cam_r2: bool | list[int]
    cam_b0: bool | list[int]
    lidar_pc: bool | list[int]


@dataclass
class _SceneMetadataV1:
    log_name: str
    scene_token: str
    map_name: str
    initial_token: str
    num_history_frames: int
    num_future_frames: int


@dataclass
class _SceneMetadataV2(_SceneMetadataV1):
    corresponding_original_scene: str = None  # v2 synthetic scenes: the original scene they were made from
    corresponding_original_initial_token: str = None


@dataclass
class Scene:
    scene_metadata: object  # SceneMetadata; the devkit's map_api and frames are left out


def __getattr__(name):
    if name == "SceneMetadata":
        return _SceneMetadataV2 if navsim.API_VERSION == 2 else _SceneMetadataV1
    raise AttributeError(name)
