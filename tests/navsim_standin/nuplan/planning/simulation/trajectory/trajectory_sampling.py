"""STAND-IN of nuPlan's ``TrajectorySampling`` (tests/navsim_standin/README.md): two of three given, the third
derived; times become floats, as in nuPlan."""

from dataclasses import dataclass


@dataclass
class TrajectorySampling:
    num_poses: int | None = None
    time_horizon: float | None = None
    interval_length: float | None = None

    def __post_init__(self):
        self.time_horizon = None if self.time_horizon is None else float(self.time_horizon)
        self.interval_length = None if self.interval_length is None else float(self.interval_length)
        if self.num_poses is None:
            self.num_poses = round(self.time_horizon / self.interval_length)
        elif self.time_horizon is None:
            self.time_horizon = self.num_poses * self.interval_length
        elif self.interval_length is None:
            self.interval_length = self.time_horizon / self.num_poses
