"""STAND-IN of ``navsim.agents.abstract_agent.AbstractAgent`` (tests/navsim_standin/README.md).

``navsim.API_VERSION`` picks the constructor: v1 ``__init__(requires_scene=False)`` (navsim v1.1), v2
``__init__(trajectory_sampling, requires_scene=False)`` (navsim main). Checked against the recorded devkit by
tests/test_navsim_standin_fixture.py.
"""

from abc import ABC, abstractmethod

import torch

import navsim


class _AgentV1(torch.nn.Module, ABC):
    def __init__(self, requires_scene: bool = False):
        super().__init__()
        self.requires_scene = requires_scene

    @abstractmethod
    def name(self) -> str: ...

    @abstractmethod
    def get_sensor_config(self): ...

    @abstractmethod
    def initialize(self) -> None: ...

    def compute_trajectory(self, agent_input):  # the devkit's default runs forward() and calls .numpy()
        raise NotImplementedError


class _AgentV2(_AgentV1):
    def __init__(self, trajectory_sampling, requires_scene: bool = False):
        super().__init__(requires_scene=requires_scene)
        self._trajectory_sampling = trajectory_sampling


def __getattr__(name):
    if name == "AbstractAgent":
        return _AgentV2 if navsim.API_VERSION == 2 else _AgentV1
    raise AttributeError(name)
