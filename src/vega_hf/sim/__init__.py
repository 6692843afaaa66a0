"""InstructScene-Sim: a procedural driving world with instruction-conditioned expert futures.

Public API (everything in the current ego frame at t0: rear axle, x forward, y left, metres / radians):

- ``generate_scene(seed: int, config: SimConfig | None = None) -> Scene`` -- deterministic in (seed, config).
- ``Scene``: ``token`` (16 hex), ``seed``, ``kind`` ("road" / "intersection" / "t_junction"),
  ``situation``, ``history_poses`` (4, 3) at t = -1.5 ... 0 s, ``intents`` (feasible intent names),
  ``futures`` {intent: (10, 3) at t = +0.5 ... +5.0 s}, ``default_intent`` (the careful driver's choice;
  ``default_future`` is its future), ``geometry`` (:class:`SceneGeometry`, routes per intent plus
  "default", each with ``reference_plan`` = that intent's first 8 future poses), ``camera``
  (:class:`Camera`: intrinsic, sensor2ego rotation / translation, image size), ``ego_velocity`` /
  ``ego_acceleration`` (2,), ``driving_commands`` {intent: one-hot (left, straight, right, unknown)},
  ``notes`` {intent: how the expert did it}.
  Methods: ``poses(intent)`` (14, 3); ``labels(intent)`` (rule-based annotator); ``render_front(t_index,
  ego_pose=None, intent=None)``; ``render_history()``; ``render_future(intent)``; ``bev(intents, t_index)``;
  ``to_examples(rng=None, render=True, include_default=None)`` -> rows of
  :func:`vega_hf.data.schema.example_features` (images as PIL).
- ``SimConfig``: image size, field of view, camera mounting, world parameters, instruction mixture.
- Intent names: ``KEEP_LANE``, ``ACCELERATE``, ``DECELERATE``, ``STOP``, ``TURN_LEFT``, ``TURN_RIGHT``,
  ``GO_STRAIGHT``, ``CHANGE_LANE_LEFT``, ``CHANGE_LANE_RIGHT``, ``FOLLOW_LEAD``, ``OVERTAKE``; ``INTENTS``;
  ``INTENT_LABELS`` (the annotator labels each intent must produce) and ``labels_agree``.
- ``InstructSceneSim`` (:mod:`vega_hf.sim.dataset`): the ``datasets`` builder (imported lazily).
- Plan checks on exported geometry: :mod:`vega_hf.sim.checks`.
"""

from vega_hf.sim.camera import Camera
from vega_hf.sim.config import (ACCELERATE, CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT, DECELERATE, FOLLOW_LEAD,
                                GO_STRAIGHT, INTENT_LABELS, INTENTS, KEEP_LANE, OVERTAKE, STOP, TURN_LEFT,
                                TURN_RIGHT, SimConfig, labels_agree)
from vega_hf.sim.geometry import SceneGeometry
from vega_hf.sim.scene import Scene, generate_scene, scene_token


def __getattr__(name):
    if name in ("InstructSceneSim", "InstructSceneSimConfig"):
        from vega_hf.sim import dataset

        return getattr(dataset, name)
    raise AttributeError(f"module 'vega_hf.sim' has no attribute {name!r}")


__all__ = [
    "generate_scene", "Scene", "SimConfig", "SceneGeometry", "Camera", "scene_token", "INTENTS", "INTENT_LABELS",
    "labels_agree", "KEEP_LANE", "ACCELERATE", "DECELERATE", "STOP", "TURN_LEFT", "TURN_RIGHT", "GO_STRAIGHT",
    "CHANGE_LANE_LEFT", "CHANGE_LANE_RIGHT", "FOLLOW_LEAD", "OVERTAKE", "InstructSceneSim", "InstructSceneSimConfig",
]
