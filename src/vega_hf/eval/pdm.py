"""The PDM score without the devkit: PDMS (NAVSIM v1) and EPDMS (NAVSIM v2), vectorised over plans.

``score_plans(plans (P, 8, 3), geometry, intent)`` interpolates, tracks and simulates every plan (and the
route's reference plan), computes every sub-metric and aggregates them with the published weights:

    PDMS  = NC x DAC x (5 EP + 5 TTC + 2 C) / 12
    EPDMS = NC x DAC x DDC x TLC x (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16

EP normalisation (the devkit scores each agent plan in one call together with PDM-Closed's plan): a plan's
progress masked by its multiplicative metrics is divided by the larger of its own and the reference plan's
masked progress when that exceeds 5 m, else EP is 1 (0 where a multiplier is 0). Each plan is normalised
against the reference alone, never against the other plans of the batch, so a batch gives the same numbers
as one call per plan. In the sim the route's ``reference_plan`` is the expert for that intent (PDM-Closed's
role); for exported NAVSIM scenes it is PDM-Closed's plan. Without one, EP is normalised by the plan alone.

Where this differs from the devkit, and why:
- v1 and v2 differ in EP (v2 also masks with DDC and TLC), TTC (v2 checks 32 steps) and comfort windows;
  both sets are reported (``ep`` / ``ttc`` for v1, ``ep_v2`` / ``ttc_v2`` for v2).
- EC needs the previous frame's simulated plan (``previous_states``). Without it EC is NaN and EPDMS uses
  the devkit's single-frame formula (5 EP + 5 TTC + 2 LK + 2 HC) / 14 (``missing_ec="exclude"``), or EC = 1
  with ``missing_ec="one"``.
- The human filter (v2: a metric the logged human also fails is waived) runs only when ``human_plan`` is
  given; a sim scene has no logged human, so by default nothing is waived. It changes the v2 columns and
  EPDMS only; ``nc`` and ``dac`` are reported unfiltered (they are v1's too).
- No reactive agents: objects follow their recorded tracks (v1.1 / v2 non-reactive setting).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np

from ..sim.geometry import SceneGeometry
from .comfort import comfort_v1, extended_comfort, history_comfort, history_states
from .metrics import (EgoGeometry, drivable_area_compliance, driving_direction_compliance, ego_areas, lane_keeping,
                      no_at_fault_collision, raw_progress, time_to_collision, traffic_light_compliance)
from .scene import ScenePrimitives, prepare_scene
from .tracking import BicycleConfig, LQRConfig, _check_plans, simulate_plans

METRIC_COLUMNS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "c", "ep_v2", "ttc_v2", "lk", "hc", "ec", "pdms", "epdms")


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
    ddc_exclude_intersections: bool = False  # the devkit code does not exclude them; navsim.md says v2 does
    lane_keeping_deviation_limit: float = 0.5  # m
    lane_keeping_horizon_window: float = 2.0  # s
    missing_ec: str = "exclude"  # "exclude" (single-frame formula / 14) or "one"
    lqr: LQRConfig = field(default_factory=LQRConfig)
    bicycle: BicycleConfig = field(default_factory=BicycleConfig)

    def __post_init__(self):
        if self.missing_ec not in ("exclude", "one"):
            raise ValueError(f"missing_ec: expected 'exclude' or 'one', got {self.missing_ec!r}")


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

    def row(self, i: int) -> dict:
        """Plan ``i``'s metrics as a flat dict of floats (a results-table row)."""
        return {k: float(getattr(self, k)[i]) for k in METRIC_COLUMNS + ("progress",)}

    def as_dict(self) -> dict:
        d = asdict(self)
        d.pop("states")
        return d


@dataclass
class _Raw:
    nc: np.ndarray
    dac: np.ndarray
    ddc: np.ndarray
    tlc: np.ndarray
    ttc: np.ndarray
    ttc_v2: np.ndarray
    c: np.ndarray
    lk: np.ndarray
    hc: np.ndarray
    progress: np.ndarray


def _raw_metrics(states: np.ndarray, prim: ScenePrimitives, config: PDMConfig) -> _Raw:
    g = prim.geometry
    dt = g.dt
    ego = EgoGeometry.from_states(states, g.ego_parameters)
    areas = ego_areas(ego, prim)
    nc, _ = no_at_fault_collision(ego, areas, prim)
    last = states.shape[1] - 1
    ttc, ttc_v2 = time_to_collision(ego, areas, prim, (last, last - 9), dt)
    exclude = areas.center_in_intersection if config.ddc_exclude_intersections else None
    ddc = driving_direction_compliance(
        ego, areas, dt, config.driving_direction_horizon, config.driving_direction_compliance_threshold,
        config.driving_direction_violation_threshold, exclude)
    return _Raw(
        nc=nc, dac=drivable_area_compliance(areas), ddc=ddc, tlc=traffic_light_compliance(ego, prim),
        ttc=ttc, ttc_v2=ttc_v2, c=comfort_v1(states, dt).all(-1).astype(np.float64),
        lk=lane_keeping(ego, areas, prim, dt, config.lane_keeping_deviation_limit,
                        config.lane_keeping_horizon_window),
        hc=history_comfort(states, history_states(g.ego, dt), dt, g.ego_parameters),
        progress=raw_progress(ego, prim),
    )


def _normalised_progress(progress, multiplier, reference_masked, threshold):
    """The devkit's EP, per plan against the reference alone. All (P,) except ``reference_masked`` (scalar)."""
    masked = progress * multiplier
    best = np.maximum(masked, reference_masked)
    ok = best > threshold
    return np.where(ok, masked / np.where(ok, best, 1.0), np.where(multiplier == 0.0, 0.0, 1.0))


def _human_filtered(raw: _Raw, human: _Raw) -> _Raw:
    """v2's human filter: every metric the human's plan fails (scores 0) is waived (set to 1)."""
    out = replace(raw)
    for name in ("nc", "dac", "ddc", "tlc", "ttc_v2", "lk", "hc"):
        if getattr(human, name)[0] == 0.0:
            setattr(out, name, np.ones_like(getattr(raw, name)))
    return out


def score_plans(plans, geometry: SceneGeometry | ScenePrimitives, intent: str = "default",
                config: PDMConfig = PDMConfig(), previous_states=None, human_plan=None) -> PDMResult:
    """Score P plans of one scene (NAVSIM v1 and v2 sub-metrics and totals).

    Args:
        plans: (P, 8, 3) or (8, 3) poses (x, y, heading) at t = 0.5 ... 4.0 s in the ego frame at t0.
        geometry: the scene (or a :func:`~vega_hf.eval.scene.prepare_scene` result, to reuse it).
        intent: which route (and reference plan) to score against; ignored when ``geometry`` is prepared.
        previous_states: (41, 11) the previous frame's simulated plan (t = -0.5 ... 3.5 s) for EC.
        human_plan: (8, 3) the logged human's plan for the v2 human filter.
    Returns:
        a :class:`PDMResult` with (P,) arrays.
    """
    plans = _check_plans(plans)
    if plans.shape[1] != 8:
        raise ValueError(f"plans: expected 8 poses at 0.5 s per plan, got {plans.shape[1]}")
    prim = geometry if isinstance(geometry, ScenePrimitives) else prepare_scene(geometry, intent)
    g = prim.geometry
    have_ref = prim.reference_plan is not None
    batch = np.concatenate([plans, prim.reference_plan[None]], axis=0) if have_ref else plans
    states = simulate_plans(batch, g.ego, g.ego_parameters, g.dt, g.num_steps, config.lqr, config.bicycle)
    raw = _raw_metrics(states, prim, config)
    p = plans.shape[0]
    raw2, human_mult = raw, 1.0
    if human_plan is not None:  # v2 only: the v1 columns and PDMS are never filtered
        human_states = simulate_plans(np.asarray(human_plan)[None], g.ego, g.ego_parameters, g.dt, g.num_steps,
                                      config.lqr, config.bicycle)
        human = _raw_metrics(human_states, prim, config)
        raw2 = _human_filtered(raw, human)
        human_mult = float(human.nc[0] * human.dac[0] * human.ddc[0] * human.tlc[0])
    mult_v1 = raw.nc * raw.dac
    # EP is normalised with the unfiltered multipliers (the devkit filters the finished per-plan result).
    mult_v2_raw = mult_v1 * raw.ddc * raw.tlc
    mult_v2 = raw2.nc * raw2.dac * raw2.ddc * raw2.tlc
    ref_v1 = float(raw.progress[p] * mult_v1[p]) if have_ref else 0.0
    ref_v2 = float(raw.progress[p] * mult_v2_raw[p]) if have_ref else 0.0
    thr = config.progress_distance_threshold
    ep = _normalised_progress(raw.progress[:p], mult_v1[:p], ref_v1, thr)
    ep_v2 = _normalised_progress(raw.progress[:p], mult_v2_raw[:p], ref_v2, thr)
    if human_mult == 0.0:  # the human's EP is 0 exactly when one of its multipliers is
        ep_v2 = np.ones_like(ep_v2)
    if previous_states is not None:
        ec = extended_comfort(states[:p], previous_states, g.dt)
    else:
        ec = np.full(p, np.nan)
    pdms = mult_v1[:p] * (config.progress_weight * ep + config.ttc_weight * raw.ttc[:p]
                          + config.comfort_weight * raw.c[:p]) / (
        config.progress_weight + config.ttc_weight + config.comfort_weight)
    weighted = (config.progress_weight * ep_v2 + config.ttc_weight * raw2.ttc_v2[:p]
                + config.lane_keeping_weight * raw2.lk[:p] + config.history_comfort_weight * raw2.hc[:p])
    total = config.progress_weight + config.ttc_weight + config.lane_keeping_weight + config.history_comfort_weight
    if previous_states is not None or config.missing_ec == "one":
        weighted = weighted + config.extended_comfort_weight * np.nan_to_num(ec, nan=1.0)
        total += config.extended_comfort_weight
    epdms = mult_v2[:p] * weighted / total
    return PDMResult(
        nc=raw.nc[:p], dac=raw.dac[:p], ddc=raw2.ddc[:p], tlc=raw2.tlc[:p], ep=ep, ttc=raw.ttc[:p], c=raw.c[:p],
        ep_v2=ep_v2, ttc_v2=raw2.ttc_v2[:p], lk=raw2.lk[:p], hc=raw2.hc[:p], ec=ec, pdms=pdms, epdms=epdms,
        progress=raw.progress[:p], reference_progress=float(raw.progress[p]) if have_ref else float("nan"),
        states=states[:p],
    )


def best_of_n(plans, geometry: SceneGeometry | ScenePrimitives, intent: str = "default", metric: str = "pdms",
              config: PDMConfig = PDMConfig()) -> tuple[int, PDMResult]:
    """Index of the best of N plans by a PDM metric (first on ties) and the scores of all of them.

    This is "best-of-N by the PDM scorer": it uses the scene's ground-truth geometry, so results selected
    this way must be reported as such (the paper's dagger rows).
    """
    if metric not in METRIC_COLUMNS:
        raise ValueError(f"metric: expected one of {METRIC_COLUMNS}, got {metric!r}")
    result = score_plans(plans, geometry, intent, config)
    return int(np.argmax(getattr(result, metric))), result
