"""The rule-based instruction annotator shared by InstructScene-Sim and the NAVSIM data path.

The paper (section 4, "Instruction Annotation") supplements its VLM instructions with closed-set
rule-based ones: "We classify scenes using speed, acceleration, and turn rate thresholds, converting them
into natural language." This module is that rule set. It looks at **poses only** (plus, optionally, the
measured ego velocity), so it runs unchanged on NAVSIM logs and on sim expert futures.

Input convention: ``poses`` is a 2 Hz scene trajectory, x forward, y left, heading CCW radians; row
``current_index`` (3) is t0 and every row after it is read. A plan covers 4 s, so InstructScene-Sim and the
instruction-following metric pass the (12, 3) trajectory t = -1.5 ... +4.0 s (``PLAN_POSES`` = 8 future
poses); so does the NAVSIM path (``vega_hf.data.instructscene.plan_horizon``: the first 12 of its 14 poses). Poses in any frame are accepted: they
are re-expressed in the frame of the t0 pose first (a no-op for ego-frame poses).

Measured quantities (all from the t0 frame):

- ``v0``: current speed. ``hypot(vx, vy)`` of the given ego velocity, else the backward difference
  ``|p[3] - p[2]| / 0.5 s``.
- ``v_end``: mean speed over the last two future intervals (t = +3.0 ... +4.0 s over 8 future poses).
- ``heading_change``: heading of the last pose relative to t0; divided by the horizon it is the mean turn
  rate.
- ``lateral_residual``: signed lateral offset of the last position from the constant-curvature arc that
  starts at t0 and ends with the final heading. An arc through the origin with heading 0 reaches
  end points whose chord angle is exactly half its heading change, so
  ``r = |p_end| * sin(atan2(y_end, x_end) - heading_change / 2)`` is 0 for lane keeping on a straight or
  constant-curvature road and about +/- one lane width after a lane change.

Labels (thresholds are the module constants below):

| axis | label | rule |
|---|---|---|
| speed | ``stay_stopped`` | ``v0 < STOPPED_SPEED`` and every future interval speed ``< STOPPED_SPEED`` |
| speed | ``stop`` | otherwise, ``v_end < STOPPED_SPEED`` |
| speed | ``accelerate`` | ``v_end - v0 > max(SPEED_DELTA_MIN, SPEED_DELTA_REL * v0)`` |
| speed | ``decelerate`` | ``v_end - v0 < -max(SPEED_DELTA_MIN, SPEED_DELTA_REL * v0)`` |
| speed | ``keep_speed`` | otherwise |
| turn | ``left`` / ``right`` | ``heading_change > TURN_HEADING`` / ``< -TURN_HEADING`` (0.15 rad/s over 4 s) |
| turn | ``straight`` | otherwise |
| lane_change | ``left`` / ``right`` | ``r > LANE_CHANGE_OFFSET`` / ``r < -LANE_CHANGE_OFFSET`` (see below) |
| lane_change | ``none`` | otherwise |

A lane change also needs ``abs(heading_change) < LANE_CHANGE_MAX_HEADING`` (a bigger heading change is part of
a turn), a path of at least ``LANE_CHANGE_MIN_TRAVEL``, and the car must steer toward the new lane: some future
heading beyond ``LANE_CHANGE_MIN_YAW`` on the side of the residual. The last rule is for junctions: a path that
runs straight and starts a right turn in the last second (not yet a turn by ``TURN_HEADING``) ends left of
the constant-curvature arc by 2-4 m, a "left lane change" to the residual, but its heading never points left.
Measured on 150 InstructScene-Sim test scenes: every expert lane change swings >= 0.09 rad toward its new
lane; every straight-then-turn path that the residual alone called a lane change swings 0.0 rad.

Known limits (poses carry no map): a lane change that is mostly done by t0 is labelled ``none``; an
S-bend can look like a lane change; a straight path through a junction onto a laterally offset lane is one
(InstructScene-Sim's junctions connect aligned lanes). A curve that starts mid-horizon toward the residual's
side at high speed leaves a residual of about ``k S^2 / 8`` (curvature step ``k`` at mid-path, path length
``S``); InstructScene-Sim bounds road curvature by speed so that this error stays below 1 m.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from vega_hf.data.schema import LANE_CHANGE_LABELS, SPEED_LABELS, TURN_LABELS
from vega_hf.utils.poses import global_to_local, wrap_angle

DEFAULT_INSTRUCTION = "Drive smoothly and safely according to the observations."

DT = 0.5  # s between poses
PLAN_POSES = 8  # future poses a plan covers (+0.5 ... +4.0 s): the horizon sim labels and the metric read
STOPPED_SPEED = 0.5  # m/s: below this the car counts as standing still
SPEED_DELTA_MIN = 2.0  # m/s: smallest speed change that counts as speeding up / slowing down
SPEED_DELTA_REL = 0.2  # ... or this fraction of the current speed, whichever is larger
TURN_HEADING = 0.6  # rad (~34 deg) of heading change over the future: 0.15 rad/s over 4 s (0.12 over 5 s)
LANE_CHANGE_OFFSET = 1.75  # m: half a 3.5 m lane
LANE_CHANGE_MIN_TRAVEL = 8.0  # m: shorter paths cannot hold a lane change
LANE_CHANGE_MAX_HEADING = 0.35  # rad: a larger heading change is (part of) a turn, not a lane change
LANE_CHANGE_MIN_YAW = 0.02  # rad: a lane change points the car toward the new lane at some time (see above)


@dataclass(frozen=True)
class InstructionLabels:
    """Closed-set labels of one trajectory and the measurements they were derived from."""

    speed: str  # one of SPEED_LABELS
    turn: str  # one of TURN_LABELS
    lane_change: str  # one of LANE_CHANGE_LABELS
    v0: float = 0.0  # m/s
    v_end: float = 0.0  # m/s
    heading_change: float = 0.0  # rad, t0 -> last pose
    lateral_residual: float = 0.0  # m, see the module docstring

    def __post_init__(self):
        for name, allowed in (("speed", SPEED_LABELS), ("turn", TURN_LABELS), ("lane_change", LANE_CHANGE_LABELS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")

    def as_dict(self) -> dict[str, str]:
        """The ``labels`` column of the example schema: {speed, turn, lane_change}."""
        return {"speed": self.speed, "turn": self.turn, "lane_change": self.lane_change}

    def measurements(self) -> dict[str, float]:
        d = asdict(self)
        return {k: d[k] for k in ("v0", "v_end", "heading_change", "lateral_residual")}


def classify_trajectory(poses, velocity=None, current_index: int = 3) -> InstructionLabels:
    """Label a 2 Hz trajectory with speed / turn / lane-change classes.

    Args:
        poses: (N, 3) (x, y, heading) at 0.5 s spacing, N >= current_index + 3; row ``current_index`` is t0.
            Usually (14, 3) in the current ego frame.
        velocity: optional (vx, vy) ego velocity at t0 in m/s (NAVSIM ``ego_dynamic_state[:2]``); when
            ``None`` the current speed is estimated from the poses.
        current_index: row of the t0 pose.
    Returns:
        :class:`InstructionLabels`.
    """
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"poses must have shape (N, 3), got {p.shape}")
    if not 0 <= current_index < p.shape[0] - 2:
        raise ValueError(f"current_index must leave >= 2 future poses in {p.shape[0]} rows, got {current_index}")
    if not np.isfinite(p).all():
        raise ValueError("poses must be finite")
    p = global_to_local(p, p[current_index].copy())
    step = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=-1) / DT  # (N-1,) interval speeds
    future_speeds = step[current_index:]
    if velocity is not None:
        vel = np.asarray(velocity, dtype=np.float64).reshape(-1)
        if vel.shape[0] < 2 or not np.isfinite(vel[:2]).all():
            raise ValueError(f"velocity must be a finite (vx, vy) pair, got {velocity!r}")
        v0 = float(np.hypot(vel[0], vel[1]))
    elif current_index > 0:
        v0 = float(step[current_index - 1])
    else:
        v0 = float(future_speeds[0])
    v_end = float(future_speeds[-2:].mean())

    if v0 < STOPPED_SPEED and future_speeds.max() < STOPPED_SPEED:
        speed = "stay_stopped"
    elif v_end < STOPPED_SPEED:
        speed = "stop"
    else:
        tau = max(SPEED_DELTA_MIN, SPEED_DELTA_REL * v0)
        dv = v_end - v0
        speed = "accelerate" if dv > tau else "decelerate" if dv < -tau else "keep_speed"

    end = p[-1]
    heading_change = float(wrap_angle(end[2]))
    travel = float(step[current_index:].sum() * DT)
    turn = "straight"
    if travel > 2.0 and heading_change > TURN_HEADING:
        turn = "left"
    elif travel > 2.0 and heading_change < -TURN_HEADING:
        turn = "right"

    chord = float(np.hypot(end[0], end[1]))
    residual = chord * float(np.sin(np.arctan2(end[1], end[0]) - heading_change / 2)) if chord > 1e-6 else 0.0
    lane_change = "none"
    if turn == "straight" and travel >= LANE_CHANGE_MIN_TRAVEL and abs(heading_change) < LANE_CHANGE_MAX_HEADING:
        headings = wrap_angle(p[current_index + 1:, 2])
        if residual > LANE_CHANGE_OFFSET and headings.max() > LANE_CHANGE_MIN_YAW:
            lane_change = "left"
        elif residual < -LANE_CHANGE_OFFSET and headings.min() < -LANE_CHANGE_MIN_YAW:
            lane_change = "right"
    return InstructionLabels(speed, turn, lane_change, v0, v_end, heading_change, residual)


# -- natural-language rendering ---------------------------------------------------------------------------
_SPEED_PHRASES = {
    "accelerate": ("speed up", "accelerate", "pick up speed", "increase your speed"),
    "decelerate": ("slow down", "reduce your speed", "ease off and slow down", "decelerate gently"),
    "stop": ("come to a stop", "stop the car", "bring the car to a halt", "brake to a stop"),
    "keep_speed": ("keep a steady speed", "maintain your current speed", "hold your speed", "keep the same pace"),
    "stay_stopped": ("stay stopped", "remain stationary", "wait where you are", "hold your position"),
}
_TURN_PHRASES = {
    "left": ("turn left", "take the left turn", "make a left turn", "go left"),
    "right": ("turn right", "take the right turn", "make a right turn", "go right"),
    "straight": ("go straight", "continue straight ahead", "keep going straight", "stay in your lane"),
}
_LANE_PHRASES = {
    "left": ("change to the left lane", "move over one lane to the left", "switch into the left lane",
             "merge into the lane on your left"),
    "right": ("change to the right lane", "move over one lane to the right", "switch into the right lane",
              "merge into the lane on your right"),
}
# {m}: manoeuvre phrase, {s}: speed phrase.
_TEMPLATES = ("{m} and {s}", "{s} and {m}", "{m} while you {s}", "please {m} and {s}", "{s}, then {m}")
_STOP_TEMPLATES = ("{m} and {s}", "{m}, then {s}", "please {m} and {s}")  # the stop comes last


def _as_rng(rng) -> np.random.Generator:
    if rng is None:
        return np.random.default_rng(0)
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)):
        return np.random.default_rng(int(rng))
    raise ValueError(f"rng must be None, an int seed or a numpy Generator, got {type(rng).__name__}")


def _pick(rng: np.random.Generator, options):
    return options[int(rng.integers(len(options)))]


def render_instruction(labels, rng=None) -> str:
    """Turn labels into one instruction sentence from the paraphrase templates.

    Args:
        labels: an :class:`InstructionLabels` or a ``{speed, turn, lane_change}`` dict.
        rng: ``None`` (seed 0), an int seed or a ``numpy.random.Generator`` (advanced in place).
    Returns:
        A sentence such as "Turn left and slow down." Deterministic for a given seed.
    """
    if isinstance(labels, InstructionLabels):
        labels = labels.as_dict()
    if not isinstance(labels, dict) or set(labels) < {"speed", "turn", "lane_change"}:
        raise ValueError("labels must be InstructionLabels or a dict with speed, turn and lane_change")
    InstructionLabels(labels["speed"], labels["turn"], labels["lane_change"])  # validates the values
    rng = _as_rng(rng)
    speed = _pick(rng, _SPEED_PHRASES[labels["speed"]])
    if labels["speed"] == "stay_stopped":
        text = speed
    elif labels["lane_change"] != "none":
        templates = _STOP_TEMPLATES if labels["speed"] == "stop" else _TEMPLATES
        text = _pick(rng, templates).format(m=_pick(rng, _LANE_PHRASES[labels["lane_change"]]), s=speed)
    elif labels["turn"] == "straight" and labels["speed"] == "stop":
        text = speed + _pick(rng, ("", " in your lane", " ahead"))
    else:
        templates = _STOP_TEMPLATES if labels["speed"] == "stop" else _TEMPLATES
        text = _pick(rng, templates).format(m=_pick(rng, _TURN_PHRASES[labels["turn"]]), s=speed)
    return text[0].upper() + text[1:] + "."


def annotate(poses, velocity=None, rng=None, current_index: int = 3) -> tuple[InstructionLabels, str]:
    """:func:`classify_trajectory` then :func:`render_instruction`: (labels, instruction text)."""
    labels = classify_trajectory(poses, velocity, current_index)
    return labels, render_instruction(labels, rng)
