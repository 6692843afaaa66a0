"""The PDM score without the devkit: PDMS (NAVSIM v1.1) and EPDMS (NAVSIM v2, navsim main), vectorised over plans.

``score_plans(plans (P, 8, 3), geometry, intent)`` interpolates, tracks and simulates every plan (and the
route's reference plan), computes every sub-metric of both versions and aggregates them:

    PDMS  = NC x DAC x (5 EP + 5 TTC + 2 C) / 12                              (v1.1 columns)
    EPDMS = NC2 x DAC2 x DDC x TLC x (5 EP2 + 5 TTC2 + 2 LK + 2 HC + 2 EC) / 16   (v2 columns)

Defaults follow the devkit's code for each version (options in :class:`PDMConfig`, one per behaviour, so
each can be switched back for a comparison):
- Simulation: both versions track with the devkit's LQR, whose velocity fit uses its banded matrix (in
  effect a penalty on the acceleration; ``LQRConfig.jerk_regularizer``, see :mod:`.tracking`).
- EP, v1.1: masked progress / max(masked progress of the plan and of the reference) when that max exceeds
  5 m, else 1 (0 where a multiplier is 0). v2: clip(raw progress / that max, 0, 1), else 1; never zeroed
  (``ep_v2_rule``). The devkit scores each agent plan in one call with PDM-Closed's plan and normalises
  over the two; here each plan is normalised against the reference alone, so a batch gives the same
  numbers as one call per plan.
- Tracks: v1.1 keeps a track that overlaps the ego box at t0 (a collision at t = 0 is scored); v2's log
  replay drops it for the whole horizon (``v2_drop_t0_overlaps``). v2 may score its own observation
  (``SceneGeometry.objects_v2``, 4 s of keyframes; v1.1 caches 5 s). Hence ``nc`` / ``ttc`` (v1.1) and
  ``nc_v2`` / ``ttc_v2`` (v2; TTC v1.1 checks steps 0-40, v2 0-31).
- DDC: v2's ``ddc`` skips steps with the box centre in an intersection (``ddc_exclude_intersections``);
  ``ddc_v1`` is v1.1's (weight 0 in PDMS, reported only).
- Human filter (v2, when ``human_plan`` is given: an ORIGINAL scene with ``human_penalty_filter``): the
  human's plan is scored alone, without PDM-Closed and without its past trajectory, and every v2 metric it
  fails (== 0) is set to 1 for the agent: NC2, DAC2, DDC, TLC, TTC2, LK. Its HC is then always 1 and its
  EP never 0, so HC and EP are never waived (``human_filter="legacy"``: the old rule that also waives them).
  EP is normalised before the filter (unfiltered multipliers), as in the devkit. v1.1 has no filter.
- Inputs: the reference may be PDM-Closed's trajectory at its own 0.1 s sampling
  (``Route.reference_trajectory``), the ego history the logged states (``EgoState.history_states``, HC), the
  red lights their own lane set (``Route.tl_lane_ids``), the t0 timestamp (``EgoState.time_us``, the
  devkit's integer-microsecond times); :mod:`.keyframes` builds tracks from 2 Hz annotations.

Remaining deviations from the devkit:
- Geometry is computed in the ego frame at t0 (the devkit: global coordinates); the rigid transform moves
  results by float rounding only (~1e-10 m at map coordinates of 1e5 m).
- Least squares solve the normal equations (the devkit forms ``pinv``): the same unique minimiser.
- An object exactly on the ego's heading line: nuPlan's relative angle is the arccos of an unclipped dot
  product, which is NaN when rounding in global coordinates pushes it above 1; the devkit then finds the
  object neither ahead nor behind (TTC ignores it from that contact on). Here the dot product is clipped
  (dead ahead). Which way the devkit falls depends on the last bit of its global coordinates, so an
  ego-frame scorer cannot reproduce it (golden scene s37 records one such case).
- Point-in-polygon and box tests are exact even-odd / separating-axis tests (the devkit: shapely, GEOS);
  they can disagree only for points exactly on an edge.
- Object boxes past their last row are extended by constant velocity when a track is shorter than the
  observation (sim scenes); devkit tracks (51 / 41 steps from :mod:`.keyframes`) need no extension.
- EC needs the previous frame's simulated plan (``previous_states``). Without it EC is NaN and EPDMS uses
  the devkit's single-frame formula (5 EP + 5 TTC + 2 LK + 2 HC) / 14 (``missing_ec="exclude"``), or EC = 1
  with ``missing_ec="one"``. The two-stage (pseudo-closed-loop) weighting of navsim main's synthetic scenes
  is not reproduced: a call scores one frame.
- In the sim the route's ``reference_plan`` is the expert for that intent (PDM-Closed's role); without a
  reference EP is normalised by the plan alone. Sim scenes carry no logged human, so by default nothing is
  waived; the sim's on-route lanes also include the ordinary lanes of the route's roadblocks (``scene.py``).
- No reactive agents: objects follow their recorded tracks (the non-reactive setting of both versions).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..sim.geometry import SceneGeometry
from .comfort import comfort_v1, extended_comfort, history_comfort, history_states
from .metrics import (
    EgoGeometry,
    drivable_area_compliance,
    driving_direction_compliance,
    ego_areas,
    lane_keeping,
    no_at_fault_collision,
    raw_progress,
    time_to_collision,
    traffic_light_compliance,
)
from .scene import ScenePrimitives, prepare_scene
from .tracking import (
    BicycleConfig,
    LQRConfig,
    _check_plans,
    initial_state,
    interpolate_plan,
    simulate,
)

METRIC_COLUMNS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "c", "ep_v2", "ttc_v2", "lk", "hc", "ec", "pdms", "epdms")
# Per-version columns kept out of METRIC_COLUMNS (the runner's tables): v2's NC / DAC (after the human filter,
# NC on the tracks v2 keeps) and v1.1's DDC (weight 0 in v1.1, intersections not excluded).
VERSION_COLUMNS = ("nc_v2", "dac_v2", "ddc_v1")
ALL_COLUMNS = METRIC_COLUMNS + VERSION_COLUMNS
EP_V2_RULES = ("devkit", "v1")
HUMAN_FILTERS = ("devkit", "legacy")


@dataclass(frozen=True)
class PDMConfig:
    """Weights and thresholds (the devkit's ``PDMScorerConfig`` v1.1 / v2 defaults)."""

    progress_weight: float = 5.0
    ttc_weight: float = 5.0
    comfort_weight: float = 2.0  # v1
    lane_keeping_weight: float = 2.0  # v2
    history_comfort_weight: float = 2.0  # v2
    extended_comfort_weight: float = 2.0  # v2
    progress_distance_threshold: float = 5.0  # m
    driving_direction_horizon: float = 1.0  # s
    driving_direction_compliance_threshold: float = 2.0  # m
    driving_direction_violation_threshold: float = 6.0  # m
    ddc_exclude_intersections: bool = True  # v2 (navsim main) skips steps with the box centre in one
    lane_keeping_deviation_limit: float = 0.5  # m
    lane_keeping_horizon_window: float = 2.0  # s
    missing_ec: str = "exclude"  # "exclude" (single-frame formula / 14) or "one"
    ep_v2_rule: str = "devkit"  # "devkit": clip(raw / max masked, 0, 1), never zeroed; "v1": v1's rule
    human_filter: str = "devkit"  # "devkit": waive what the human fails, never EP / HC; "legacy": also EP, HC
    v2_drop_t0_overlaps: bool = True  # v2 log replay drops tracks overlapping the ego at t0
    history_from_states: bool = True  # HC pads with EgoState.history_states when given
    use_tl_lane_ids: bool = True  # red lights on Route.tl_lane_ids when given (applied by prepare_scene)
    reference_from_trajectory: bool = True  # Route.reference_trajectory at 0.1 s (applied by prepare_scene)
    lqr: LQRConfig = field(default_factory=LQRConfig)
    bicycle: BicycleConfig = field(default_factory=BicycleConfig)

    def __post_init__(self):
        if self.missing_ec not in ("exclude", "one"):
            raise ValueError(f"missing_ec: expected 'exclude' or 'one', got {self.missing_ec!r}")
        if self.ep_v2_rule not in EP_V2_RULES:
            raise ValueError(f"ep_v2_rule: expected one of {EP_V2_RULES}, got {self.ep_v2_rule!r}")
        if self.human_filter not in HUMAN_FILTERS:
            raise ValueError(f"human_filter: expected one of {HUMAN_FILTERS}, got {self.human_filter!r}")


@dataclass
class PDMResult:
    """Every sub-metric per plan, (P,) float arrays, plus the simulated states (P, 41, 11)."""

    nc: np.ndarray
    dac: np.ndarray
    ddc: np.ndarray
    tlc: np.ndarray
    ep: np.ndarray
    ttc: np.ndarray
    c: np.ndarray
    ep_v2: np.ndarray
    ttc_v2: np.ndarray
    lk: np.ndarray
    hc: np.ndarray
    ec: np.ndarray
    pdms: np.ndarray
    epdms: np.ndarray
    progress: np.ndarray  # raw metres along the route centerline
    reference_progress: float
    states: np.ndarray = field(repr=False)
    nc_v2: np.ndarray | None = None
    dac_v2: np.ndarray | None = None
    ddc_v1: np.ndarray | None = None
    reference_states: np.ndarray | None = field(default=None, repr=False)  # (41, 11) the simulated reference

    def row(self, i: int, all_columns: bool = False) -> dict:
        """Plan ``i``'s metrics as a flat dict of floats (a results-table row; ``all_columns`` adds
        ``VERSION_COLUMNS``)."""
        names = (ALL_COLUMNS if all_columns else METRIC_COLUMNS) + ("progress",)
        return {k: float(getattr(self, k)[i]) for k in names}

    def as_dict(self) -> dict:
        d = asdict(self)
        d.pop("states")
        d.pop("reference_states")
        return d


@dataclass
class _Raw:
    """Unaggregated sub-metrics per simulated plan, (N,) each."""

    nc: np.ndarray  # v1.1 tracks
    nc_v2: np.ndarray  # v2 tracks
    dac: np.ndarray
    ddc_v1: np.ndarray
    ddc: np.ndarray  # v2
    tlc: np.ndarray
    ttc: np.ndarray
    ttc_v2: np.ndarray
    c: np.ndarray
    lk: np.ndarray
    hc: np.ndarray
    progress: np.ndarray


def _collisions(ego, areas, prim: ScenePrimitives, config: PDMConfig, last: int):
    """NC and TTC of both versions; one pass when v2 scores the same tracks as v1.1."""
    v2 = prim.for_version("v2", config.v2_drop_t0_overlaps)
    nc, _ = no_at_fault_collision(ego, areas, prim)
    if v2 is prim:
        ttc, ttc_v2 = time_to_collision(ego, areas, prim, (last, last - 9), prim.geometry.dt)
        return nc, nc, ttc, ttc_v2
    (ttc,) = time_to_collision(ego, areas, prim, (last,), prim.geometry.dt)
    nc_v2, _ = no_at_fault_collision(ego, areas, v2)
    (ttc_v2,) = time_to_collision(ego, areas, v2, (last - 9,), prim.geometry.dt)
    return nc, nc_v2, ttc, ttc_v2


def _raw_metrics(states: np.ndarray, prim: ScenePrimitives, config: PDMConfig, history) -> _Raw:
    """Every sub-metric of (N, T, 11) simulated states. ``history``: (K, 11) states HC prepends, or False
    for HC = 1 (the devkit's value when it scores without a past trajectory, as for the human plan)."""
    g = prim.geometry
    dt = g.dt
    ego = EgoGeometry.from_states(states, g.ego_parameters)
    areas = ego_areas(ego, prim)
    nc, nc_v2, ttc, ttc_v2 = _collisions(ego, areas, prim, config, states.shape[1] - 1)
    ddc_args = (config.driving_direction_horizon, config.driving_direction_compliance_threshold,
                config.driving_direction_violation_threshold)
    ddc_v1 = driving_direction_compliance(ego, areas, dt, *ddc_args)
    ddc = ddc_v1
    if config.ddc_exclude_intersections and areas.center_in_intersection.any():
        ddc = driving_direction_compliance(ego, areas, dt, *ddc_args, areas.center_in_intersection)
    hc = history_comfort(states, history, dt, g.ego_parameters) if history is not False else np.ones(len(states))
    return _Raw(
        nc=nc, nc_v2=nc_v2, dac=drivable_area_compliance(areas), ddc_v1=ddc_v1, ddc=ddc,
        tlc=traffic_light_compliance(ego, prim), ttc=ttc, ttc_v2=ttc_v2,
        c=comfort_v1(states, dt).all(-1).astype(np.float64),
        lk=lane_keeping(ego, areas, prim, dt, config.lane_keeping_deviation_limit, config.lane_keeping_horizon_window),
        hc=hc, progress=raw_progress(ego, prim),
    )


def _ep_v1(progress, multiplier, reference_masked, threshold):
    """v1.1's EP per plan against the reference alone: masked / max(masked, reference masked) when that
    exceeds ``threshold``, else 1 (0 where a multiplier is 0). All (P,) except ``reference_masked``."""
    masked = progress * multiplier
    best = np.maximum(masked, reference_masked)
    ok = best > threshold
    return np.where(ok, masked / np.where(ok, best, 1.0), np.where(multiplier == 0.0, 0.0, 1.0))


def _ep_v2(progress, multiplier, reference_masked, threshold):
    """navsim main's EP: clip(raw / max(masked, reference masked), 0, 1) when that max exceeds
    ``threshold``, else 1; the plan's own progress is not masked, and a failed multiplier does not zero it."""
    best = np.maximum(progress * multiplier, reference_masked)
    ok = best > threshold
    return np.where(ok, np.clip(progress / np.where(ok, best, 1.0), 0.0, 1.0), 1.0)


_FILTERED = ("nc_v2", "dac", "ddc", "tlc", "ttc_v2", "lk", "hc")


def _human_waivers(prim, config: PDMConfig, human_plan, start, refs_kwargs) -> dict:
    """v2's human filter: {metric: True} for every v2 metric the logged human's plan fails (scores 0).

    The devkit scores the human plan alone (no PDM-Closed) and without the past trajectory, so its HC is 1
    and its EP never 0: ``"devkit"`` never waives either. ``"legacy"`` (the old rule) scores HC with the
    history and waives EP when a human multiplier is 0.
    """
    g = prim.geometry
    human_ref = interpolate_plan(human_plan[None], **refs_kwargs)
    states = simulate(human_ref, start, g.ego_parameters, g.dt, config.lqr, config.bicycle)
    legacy = config.human_filter == "legacy"
    human = _raw_metrics(states, prim, config, history_states(g.ego, g.dt, from_states=config.history_from_states)
                         if legacy else False)
    waive = {name: bool(getattr(human, name)[0] == 0.0) for name in _FILTERED}
    mult = float(human.nc_v2[0] * human.dac[0] * human.ddc[0] * human.tlc[0])
    if legacy:
        waive["ep_v2"] = mult == 0.0
    else:
        rule = _ep_v2 if config.ep_v2_rule == "devkit" else _ep_v1
        waive["ep_v2"] = bool(rule(human.progress, np.array([mult]), 0.0, config.progress_distance_threshold)[0] == 0)
    return waive


def _check_previous_states(previous_states, num_steps):
    prev = np.asarray(previous_states, dtype=np.float64)
    if prev.shape[-2:] != (num_steps, 11) or not np.isfinite(prev).all():
        raise ValueError(f"previous_states: expected finite ({num_steps}, 11) states, got shape {prev.shape}")
    return prev


def score_plans(plans, geometry: SceneGeometry | ScenePrimitives, intent: str = "default",
                config: PDMConfig = PDMConfig(), previous_states=None, human_plan=None) -> PDMResult:
    """Score P plans of one scene (NAVSIM v1.1 and v2 sub-metrics and totals).

    Args:
        plans: (P, 8, 3) or (8, 3) poses (x, y, heading) at t = 0.5 ... 4.0 s in the ego frame at t0.
        geometry: the scene (or a :func:`~vega_hf.eval.scene.prepare_scene` result, to reuse it; then
            ``config.use_tl_lane_ids`` / ``reference_from_trajectory`` are those it was prepared with).
        intent: which route (and reference plan) to score against; ignored when ``geometry`` is prepared.
        previous_states: (41, 11) the previous frame's simulated plan (t = -0.5 ... 3.5 s) for EC.
        human_plan: (8, 3) the logged human's plan for the v2 human filter.
    Returns:
        a :class:`PDMResult` with (P,) arrays.
    """
    plans = _check_plans(plans)
    if plans.shape[1] != 8:
        raise ValueError(f"plans: expected 8 poses at 0.5 s per plan, got {plans.shape[1]}")
    prim = geometry if isinstance(geometry, ScenePrimitives) else prepare_scene(
        geometry, intent, use_tl_lane_ids=config.use_tl_lane_ids,
        reference_from_trajectory=config.reference_from_trajectory)
    g = prim.geometry
    if previous_states is not None:
        previous_states = _check_previous_states(previous_states, g.num_steps)
    if human_plan is not None:
        human_plan = np.asarray(human_plan, dtype=np.float64)
        if human_plan.shape != (8, 3) or not np.isfinite(human_plan).all():
            raise ValueError(f"human_plan: expected finite (8, 3) poses at 0.5 s, got shape {human_plan.shape}")
    p = plans.shape[0]
    refs_kwargs = {"dt": g.dt, "num_steps": g.num_steps, "time_us": getattr(g.ego, "time_us", None)}
    refs = interpolate_plan(plans, **refs_kwargs)
    have_ref = prim.reference_poses is not None
    if have_ref:
        refs = np.concatenate([refs, prim.reference_poses[None]], axis=0)
    start = initial_state(g.ego, g.ego_parameters)
    states = simulate(refs, start, g.ego_parameters, g.dt, config.lqr, config.bicycle)
    raw = _raw_metrics(states, prim, config, history_states(g.ego, g.dt, from_states=config.history_from_states))
    thr = config.progress_distance_threshold
    mult_v1 = raw.nc * raw.dac
    mult_v2 = raw.nc_v2 * raw.dac * raw.ddc * raw.tlc  # unfiltered: EP is normalised before the filter
    ref_v1 = float(raw.progress[p] * mult_v1[p]) if have_ref else 0.0
    ref_v2 = float(raw.progress[p] * mult_v2[p]) if have_ref else 0.0
    ep = _ep_v1(raw.progress[:p], mult_v1[:p], ref_v1, thr)
    ep_v2 = (_ep_v2 if config.ep_v2_rule == "devkit" else _ep_v1)(raw.progress[:p], mult_v2[:p], ref_v2, thr)
    v2 = {name: getattr(raw, name)[:p] for name in _FILTERED}
    v2["ep_v2"] = ep_v2
    if human_plan is not None:  # v2 only: the v1.1 columns and PDMS are never filtered
        for name, waived in _human_waivers(prim, config, human_plan, start, refs_kwargs).items():
            if waived:
                v2[name] = np.ones(p)
    ec = extended_comfort(states[:p], previous_states, g.dt) if previous_states is not None else np.full(p, np.nan)
    c = config
    pdms = mult_v1[:p] * (c.progress_weight * ep + c.ttc_weight * raw.ttc[:p] + c.comfort_weight * raw.c[:p]) / (
        c.progress_weight + c.ttc_weight + c.comfort_weight)
    weighted = (c.progress_weight * v2["ep_v2"] + c.ttc_weight * v2["ttc_v2"] + c.lane_keeping_weight * v2["lk"]
                + c.history_comfort_weight * v2["hc"])
    total = c.progress_weight + c.ttc_weight + c.lane_keeping_weight + c.history_comfort_weight
    if previous_states is not None or c.missing_ec == "one":
        weighted = weighted + c.extended_comfort_weight * np.nan_to_num(ec, nan=1.0)
        total += c.extended_comfort_weight
    epdms = v2["nc_v2"] * v2["dac"] * v2["ddc"] * v2["tlc"] * weighted / total
    return PDMResult(
        nc=raw.nc[:p], dac=raw.dac[:p], ddc=v2["ddc"], tlc=v2["tlc"], ep=ep, ttc=raw.ttc[:p], c=raw.c[:p],
        ep_v2=v2["ep_v2"], ttc_v2=v2["ttc_v2"], lk=v2["lk"], hc=v2["hc"], ec=ec, pdms=pdms, epdms=epdms,
        progress=raw.progress[:p], reference_progress=float(raw.progress[p]) if have_ref else float("nan"),
        states=states[:p], nc_v2=v2["nc_v2"], dac_v2=v2["dac"], ddc_v1=raw.ddc_v1[:p],
        reference_states=states[p] if have_ref else None,
    )


def best_of_n(plans, geometry: SceneGeometry | ScenePrimitives, intent: str = "default", metric: str = "pdms",
              config: PDMConfig = PDMConfig()) -> tuple[int, PDMResult]:
    """Index of the best of N plans by a PDM metric (first on ties) and the scores of all of them.

    This is "best-of-N by the PDM scorer": it uses the scene's ground-truth geometry, so results selected
    this way must be reported as such (the paper's dagger rows).
    """
    if metric not in ALL_COLUMNS:
        raise ValueError(f"metric: expected one of {ALL_COLUMNS}, got {metric!r}")
    result = score_plans(plans, geometry, intent, config)
    return int(np.argmax(getattr(result, metric))), result
