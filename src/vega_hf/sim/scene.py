"""``generate_scene(seed, config) -> Scene``: one deterministic InstructScene-Sim scene.

A :class:`Scene` holds, in the **current ego frame at t0** (rear axle, x forward, y left): the 4 history
poses (t = -1.5 ... 0 s), one expert future (10 poses, t = +0.5 ... +5 s) per feasible intent, the
default intent (the careful driver's choice, normally ``keep_lane``), the ``SceneGeometry`` for the
scorer, the camera model, and renderers for the front camera and a bird's-eye view. ``to_examples``
turns it into rows of the shared dataset schema (:func:`vega_hf.data.schema.example_features`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from vega_hf.data.instructions import PLAN_POSES, classify_trajectory
from vega_hf.utils.poses import global_to_local
from vega_hf.sim import config as C
from vega_hf.sim.camera import Camera
from vega_hf.sim.config import SimConfig
from vega_hf.sim.expert import PlanContext, frenet_to_global
from vega_hf.sim.export import export_geometry
from vega_hf.sim.intents import plan_intents
from vega_hf.sim.paths import Path
from vega_hf.sim.scenario import (build_routes, default_turn, ego_history_states, sample_agents, sample_ego,
                                  sample_world, simulate_clean)
from vega_hf.sim.traffic import T0_INDEX

FUTURE_STEPS = np.arange(5, 51, 5)  # indices of +0.5 ... +5.0 s in the planner's 0.1 s grid
DEFAULT_ORDER = (C.KEEP_LANE, C.FOLLOW_LEAD, C.STOP, C.GO_STRAIGHT, C.TURN_RIGHT, C.TURN_LEFT, C.DECELERATE)


def scene_token(seed: int) -> str:
    """16 hex characters derived from the seed (NAVSIM tokens are 16 hex characters too)."""
    return hashlib.blake2b(f"instructscene-sim-{seed}".encode(), digest_size=8).hexdigest()


@dataclass
class Scene:
    token: str
    seed: int
    config: SimConfig
    kind: str  # "road" | "intersection" | "t_junction"
    situation: str  # the ego's situation at t0 (e.g. "braking_for_light", "in_junction")
    history_poses: np.ndarray  # (4, 3) ego frame
    intents: list[str]  # feasible intents, in INTENTS order
    futures: dict[str, np.ndarray]  # intent -> (10, 3) ego frame, t = +0.5 ... +5.0 s
    default_intent: str
    geometry: object  # SceneGeometry
    camera: Camera
    ego_velocity: np.ndarray  # (2,) ego frame m/s
    ego_acceleration: np.ndarray  # (2,) ego frame m/s^2
    driving_commands: dict[str, list[int]]  # intent -> one-hot (left, straight, right, unknown)
    notes: dict[str, str]  # intent -> how the expert did it (e.g. "stop_line", "behind_lead")
    _internal: dict = field(default_factory=dict, repr=False)

    # -- poses and labels ---------------------------------------------------------------------------------
    @property
    def default_future(self) -> np.ndarray:
        return self.futures[self.default_intent]

    def poses(self, intent: str | None = None) -> np.ndarray:
        """(14, 3) history + future of ``intent`` (default intent when None) in the ego frame."""
        intent = intent or self.default_intent
        if intent not in self.futures:
            raise ValueError(f"intent must be one of the feasible intents {self.intents}, got {intent!r}")
        return np.concatenate([self.history_poses, self.futures[intent]])

    def labels(self, intent: str | None = None):
        """Rule-based annotator labels of the intent's expert future over the plan horizon (the first
        ``PLAN_POSES`` = 8 future poses, +0.5 ... +4.0 s), the horizon a plan covers and the metric labels: an
        instruction must not describe what only the 5th second shows (:class:`InstructionLabels`)."""
        return classify_trajectory(self.poses(intent)[: len(self.history_poses) + PLAN_POSES],
                                   velocity=self.ego_velocity)

    # -- rendering ----------------------------------------------------------------------------------------
    def world(self):
        """The decorated world (global frame): roads plus paint and buildings for pictures."""
        world = self._internal["world"]
        if world._decor:
            world.decorate(np.random.default_rng(np.random.SeedSequence([self.seed, 0xDEC0])))
        return world

    def _renderer(self):
        if "renderer" not in self._internal:
            from vega_hf.sim.render import FrontRenderer

            i = self._internal
            i["renderer"] = FrontRenderer(self.camera, self.config, self.world(), i["tracks"], i["signals"])
        return self._internal["renderer"]

    def render_front(self, t_index: int, ego_pose=None, intent: str | None = None):
        """Front camera image (PIL, ``config`` size) at scene frame ``t_index`` (0..13; 3 = t0, 2 Hz).

        ``ego_pose`` (3,) in the t0 ego frame places the camera (any pose, e.g. a model's plan); by default the
        history pose (t_index <= 3) or the pose of ``intent``'s expert future. Other traffic is shown at that
        frame's time.
        """
        if not 0 <= t_index <= 13:
            raise ValueError(f"t_index must be in 0..13, got {t_index}")
        if ego_pose is None:
            ego_pose = self.poses(intent)[t_index]
        ego_pose = np.asarray(ego_pose, dtype=np.float64)
        if ego_pose.shape != (3,) or not np.isfinite(ego_pose).all():
            raise ValueError(f"ego_pose must be a finite (x, y, heading) of shape (3,), got shape {ego_pose.shape}")
        origin = self._internal["origin"]
        from vega_hf.utils.poses import local_to_global

        glob = local_to_global(ego_pose[None], origin)[0]
        return self._renderer().render(glob, T0_INDEX + 5 * (t_index - 3))

    def render_history(self) -> list:
        """The 4 history front images (t = -1.5 ... 0 s)."""
        return [self.render_front(i) for i in range(4)]

    def render_future(self, intent: str | None = None, num: int = 8) -> list:
        """Front images along ``intent``'s expert future at t = +0.5 ... (num x 0.5 s)."""
        return [self.render_front(4 + i, intent=intent) for i in range(num)]

    def bev(self, intents=None, t_index: int = 3, size: int = 256, resolution: float = 0.4):
        """Bird's-eye raster (PIL) around the ego at t0 with the futures of ``intents`` (all when None)."""
        from vega_hf.sim.bev import render_bev

        return render_bev(self, self.intents if intents is None else intents, t_index, size, resolution)

    def to_examples(self, rng=None, render: bool = True, include_default: bool | None = None) -> list[dict]:
        """Dataset rows (schema of ``example_features()``): one per feasible intent, plus optionally a
        (default instruction, default future) row. See :mod:`vega_hf.sim.examples`."""
        from vega_hf.sim.examples import scene_examples

        return scene_examples(self, rng, render, include_default)


def generate_scene(seed: int, config: SimConfig | None = None) -> Scene:
    """Generate the scene of ``seed`` (deterministic: same seed and config -> identical scene)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    cfg = config or SimConfig()
    if not isinstance(cfg, SimConfig):
        raise ValueError(f"config must be a SimConfig or None, got {type(cfg).__name__}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x51AC]))
    for _ in range(cfg.max_attempts):
        built = _attempt(rng, cfg)
        if built is not None:
            return _make_scene(int(seed), cfg, *built)
    raise RuntimeError(f"no consistent scene for seed {seed} after {cfg.max_attempts} attempts")


def _attempt(rng, cfg):
    world, v_lim, signals = sample_world(rng, cfg)
    turn = default_turn(rng, world)
    ego = sample_ego(rng, world, v_lim, signals, turn)
    lanes = [world.lanes[i] for i in ego.lane_ids]
    path = Path.from_lanes(lanes)
    agents = sample_agents(rng, world, v_lim, ego)
    tracks = simulate_clean(agents, signals, ego_history_states(path, ego))
    routes = build_routes(world, ego)
    ctx = PlanContext(world, tracks, signals, v_lim, ego.v0, ego.a0, ego.history)
    plans = plan_intents(ctx, routes, [i for i in C.INTENTS if i in cfg.intents])
    default = next((i for i in DEFAULT_ORDER if i in plans), None)
    if default is None:
        return None
    return world, v_lim, signals, ego, tracks, routes, plans, default


def _make_scene(seed, cfg, world, v_lim, signals, ego, tracks, routes, plans, default) -> Scene:
    origin = ego.history[-1].copy()
    to_ego = lambda p: global_to_local(np.asarray(p, dtype=np.float64), origin)  # noqa: E731
    history = to_ego(ego.history)
    history[-1] = 0.0
    futures = {i: to_ego(p.poses[FUTURE_STEPS]) for i, p in plans.items()}
    path = routes["default"].path
    kappa = float(path.curvature_at(routes["default"].s0))
    velocity = np.array([ego.v0, 0.0])
    acceleration = np.array([ego.a0, ego.v0 ** 2 * kappa])
    token = scene_token(seed)
    camera = Camera.from_config(cfg)
    geometry = export_geometry(token, world, tracks, signals, routes, plans, default, origin, history, velocity,
                               acceleration, float(np.arctan(3.089 * kappa)))
    commands = {i: _command(p.route, routes["default"]) for i, p in plans.items()}
    return Scene(token, seed, cfg, world.kind, ego.situation, history, list(plans), futures, default, geometry, camera,
                 velocity, acceleration, commands, {i: p.note for i, p in plans.items()},
                 {"world": world, "tracks": tracks, "signals": signals, "origin": origin, "plans": plans,
                  "routes": routes, "v_lim": v_lim})


def _command(route, default) -> list[int]:
    """NAVSIM driving command one-hot (left, straight, right, unknown) from the route's next turn."""
    turn = route.turn
    if turn is None:
        turn = default.turn or "straight"
    return [int(turn == "left"), int(turn == "straight"), int(turn == "right"), 0]


__all__ = ["Scene", "generate_scene", "scene_token", "frenet_to_global"]
