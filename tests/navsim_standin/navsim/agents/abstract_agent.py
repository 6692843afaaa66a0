"""STAND-IN of ``navsim.agents.abstract_agent.AbstractAgent`` (tests/navsim_standin/README.md).

``API_VERSION`` switches between the v1 constructor ``__init__(requires_scene=False)`` and the v2 one
``__init__(trajectory_sampling, requires_scene=False)``; tests set it and reload the adapter.
"""

from abc import ABC, abstractmethod

import torch

API_VERSION = 2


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
        return _AgentV2 if API_VERSION == 2 else _AgentV1
    raise AttributeError(name)
