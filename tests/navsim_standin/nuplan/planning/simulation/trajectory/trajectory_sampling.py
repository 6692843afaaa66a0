"""STAND-IN of nuPlan's ``TrajectorySampling`` (tests/navsim_standin/README.md): two of three given."""

from dataclasses import dataclass
from typing import Optional


@dataclass
class TrajectorySampling:
    num_poses: Optional[int] = None
    time_horizon: Optional[float] = None
    interval_length: Optional[float] = None

    def __post_init__(self):
        if self.num_poses is None:
            self.num_poses = int(round(self.time_horizon / self.interval_length))
        elif self.time_horizon is None:
            self.time_horizon = self.num_poses * self.interval_length
        elif self.interval_length is None:
            self.interval_length = self.time_horizon / self.num_poses
