"""Map-free stand-ins for the devkit's metric cache and PDM score, used by check_devkit.py (README.md here).

The exported OpenScene tree has no nuPlan map, and the devkit's metric caching and PDM scorer need one. So the
check writes, in the devkit's own cache layout, a :class:`LogMetricCache` per token (the log's ego state and the
expert future), and :func:`map_free_pdm_score` replaces ``pdm_score`` in the devkit scripts: it runs the devkit's
own map-free steps on the agent's ``Trajectory`` (``transform_trajectory``, ``get_trajectory_as_array``,
``PDMSimulator.simulate_proposals``) and returns the devkit's result type with the map-based scores NaN.

A module of its own so the lzma pickles unpickle by name in the devkit's loaders.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import numpy as np

RECORDS: dict[str, dict] = {}  # "<pass>/<token>" -> what the devkit handed to the scorer
CURRENT_PASS = {"name": None}


@dataclasses.dataclass
class LogMetricCache:
    """The metric-cache attributes the devkit scripts read outside the scorer, from one exported log."""

    token: str
    log_name: str
    scene_type: int  # navsim main's SceneFrameType: 0 original, 1 synthetic
    ego_state: object  # nuPlan EgoState of the current frame (rear axle, global)
    expert_poses: np.ndarray  # (8, 3) the log's future in the current ego frame

    @property
    def timepoint(self):
        return self.ego_state.time_point


def ego_state_from_scene(scene):
    """nuPlan ``EgoState`` of a devkit ``Scene``'s current frame, as metric caching would build it."""
    from nuplan.common.actor_state.ego_state import EgoState
    from nuplan.common.actor_state.state_representation import (
        StateSE2,
        StateVector2D,
        TimePoint,
    )
    from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters

    frame = scene.frames[scene.scene_metadata.num_history_frames - 1]
    status = frame.ego_status  # global frame in a Scene
    return EgoState.build_from_rear_axle(
        StateSE2(*map(float, status.ego_pose)), StateVector2D(*map(float, status.ego_velocity)),
        StateVector2D(*map(float, status.ego_acceleration)), 0.0, TimePoint(int(frame.timestamp)),
        get_pacifica_parameters())


def map_free_pdm_score(metric_cache, model_trajectory, future_sampling, simulator, scorer,
                       traffic_agents_policy=None):
    """Drop-in for the devkit's ``pdm_score`` (v1.1: 5 arguments, main: 6) without the map-based scorer."""
    from navsim.common.dataclasses import PDMResults
    from navsim.evaluate import pdm_score as ps
    from nuplan.common.actor_state.state_representation import StateSE2
    from nuplan.common.geometry.convert import relative_to_absolute_poses

    ego = metric_cache.ego_state
    pred = ps.transform_trajectory(model_trajectory, ego)
    states = ps.get_trajectory_as_array(pred, future_sampling, ego.time_point)
    simulated = simulator.simulate_proposals(states[None], ego)
    poses = np.asarray(model_trajectory.poses, dtype=np.float64)
    end = relative_to_absolute_poses(ego.rear_axle, [StateSE2(*poses[-1])])[0]
    RECORDS[f"{CURRENT_PASS['name']}/{metric_cache.token}"] = {
        "poses": poses.tolist(),
        "sampling": [model_trajectory.trajectory_sampling.num_poses,
                     model_trajectory.trajectory_sampling.interval_length],
        "scene_type": int(metric_cache.scene_type),
        "simulated_steps": int(simulated.shape[1]),
        # how far the devkit's LQR + bicycle model ends from the plan's endpoint: large if poses were misread
        "tracking_offset_m": float(math.hypot(simulated[0, -1, 0] - end.x, simulated[0, -1, 1] - end.y)),
        "ade_to_expert_m": float(np.linalg.norm(poses[:, :2] - metric_cache.expert_poses[:, :2], axis=-1).mean()),
    }
    nan = {f.name: math.nan for f in dataclasses.fields(PDMResults)}
    if traffic_agents_policy is None:  # navsim v1.1: the dataclass
        return PDMResults(**nan)
    import pandas as pd  # navsim main: a one-row frame and the simulated ego states

    return pd.DataFrame([PDMResults(**nan)]), simulated[0]


class StopAfterReading(BaseException):
    """Raised where navsim main's submission scoring turns to aggregating real scores (a BaseException: the
    devkit's ``except Exception`` around that step must not swallow it)."""


def stop_before_aggregation(*args, **kwargs):
    raise StopAfterReading


class KeyRecorder(dict):
    """A dict that notes every key read with ``[]``: which submission keys the devkit's reader uses."""

    read: ClassVar[list] = []

    def __getitem__(self, key):
        KeyRecorder.read.append(key)
        return super().__getitem__(key)


class RecordingPickle:
    """Stands in for the ``pickle`` module inside one devkit script: ``load`` returns a :class:`KeyRecorder`."""

    def __init__(self, real):
        self._real = real

    def load(self, f, *args, **kwargs):
        obj = self._real.load(f, *args, **kwargs)
        return KeyRecorder(obj) if isinstance(obj, dict) else obj

    def __getattr__(self, name):
        return getattr(self._real, name)
