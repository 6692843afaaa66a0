"""Other traffic: signal plans and the agents' motion (IDM car following along fixed lane paths).

Agents do not react to the ego (like NAVSIM's non-reactive log replay): their tracks are computed once,
before the ego is planned, and the ego's expert plans around them. They react to each other (IDM on the
agent ahead on a shared lane) and to their traffic lights (a stop line is an obstacle while the light is
yellow or red and the agent can still stop).

Time axis: ``TIMES`` = -1.5 ... +5.0 s every 0.1 s (66 states); index ``T0_INDEX`` (15) is t0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vega_hf.sim.paths import Path

DT = 0.1
TIMES = np.round(np.arange(-15, 51) * DT, 10)
T0_INDEX = 15
GREEN, YELLOW, RED = 0, 1, 2

# IDM (Treiber) parameters for the other agents.
IDM_S0 = 2.5  # m standstill gap
IDM_T = 1.3  # s time headway
IDM_B = 2.0  # m/s^2 comfortable braking
AGENT_MAX_BRAKE = 5.0  # m/s^2 strongest braking an agent uses to stop at a line


@dataclass
class SignalPlan:
    """Fixed-time two-phase plan: group A (W/E) green, yellow, all-red, then group B, ... ``offset`` shifts it."""

    green_a: float
    green_b: float
    offset: float
    yellow: float = 3.0
    all_red: float = 1.5

    @property
    def cycle(self) -> float:
        return self.green_a + self.green_b + 2 * (self.yellow + self.all_red)

    def state(self, group: str, t) -> np.ndarray:
        """State (GREEN / YELLOW / RED) of ``group`` at times ``t`` (s, any shape)."""
        tc = np.mod(np.asarray(t, dtype=np.float64) + self.offset, self.cycle)
        start = 0.0 if group == "A" else self.green_a + self.yellow + self.all_red
        green = self.green_a if group == "A" else self.green_b
        rel = np.mod(tc - start, self.cycle)
        return np.where(rel < green, GREEN, np.where(rel < green + self.yellow, YELLOW, RED)).astype(np.int8)


@dataclass
class Agent:
    """A vehicle driving a lane path, or a static object (``path`` None, ``pose`` fixed)."""

    agent_id: str
    category: str  # vehicle | traffic_cone | ...
    size: tuple[float, float, float]  # length, width, height
    color: tuple[int, int, int]
    path: Path | None = None
    s_init: float = 0.0  # arclength of the box centre at TIMES[0]
    v_init: float = 0.0
    v_des: float = 10.0
    a_max: float = 1.5
    pose: np.ndarray | None = None  # static objects: (3,)
    stop_lines: list[tuple[float, str]] = field(default_factory=list)  # (s of the line, signal group)
    slow_down: tuple[float, float] | None = None  # (t, v): from time t on the agent wants speed v (traffic ahead)


@dataclass
class Tracks:
    """Agent states over ``TIMES``: poses (A, 66, 3) global, speeds (A, 66), velocities (A, 66, 2) global,
    ``s`` (A, 66) arclength along each agent's own path (NaN for static objects)."""

    agents: list[Agent]
    poses: np.ndarray
    speeds: np.ndarray
    velocities: np.ndarray
    s: np.ndarray


def allowed_speed(path: Path, v_des: float, a_lat: float = 2.0, decel: float = 1.5,
                  yaw_rate: float = 0.55) -> np.ndarray:
    """Speed limit along ``path.s`` from curvature (``sqrt(a_lat / |k|)``, ``yaw_rate / |k|``) with braking
    look-ahead (``decel``)."""
    k = np.maximum(np.abs(path.curvature), 1e-6)
    v = np.minimum(v_des, np.minimum(np.sqrt(a_lat / k), yaw_rate / k))
    # v_i^2 = min_{j >= i} (v_j^2 + 2 decel (s_j - s_i)): a reverse running minimum.
    m = np.minimum.accumulate((v ** 2 + 2 * decel * path.s)[::-1])[::-1]
    return np.sqrt(np.maximum(m - 2 * decel * path.s, 0.0))


def _shared_offsets(agents: list[Agent]) -> tuple[np.ndarray, np.ndarray]:
    """For moving agents i, j: offset so that s_j + off[i, j] is j's arclength on i's path, and the
    smallest s_j for which j is on a lane of i's path (inf where their paths share no lane)."""
    n = len(agents)
    off = np.full((n, n), np.nan)
    start = np.full((n, n), np.inf)
    for i, a in enumerate(agents):
        lanes_i = {lid: (s0, s1) for lid, s0, s1 in a.path.spans}
        for j, b in enumerate(agents):
            if i == j:
                continue
            for lid, s0, _ in b.path.spans:
                if lid in lanes_i:
                    off[i, j] = lanes_i[lid][0] - s0
                    start[i, j] = s0
                    break
    return off, start


def simulate(agents: list[Agent], signals: SignalPlan | None) -> Tracks:
    """Roll every agent forward over ``TIMES`` with IDM, lights and curvature limits."""
    moving = [a for a in agents if a.path is not None]
    n, steps = len(moving), len(TIMES)
    s = np.array([a.s_init for a in moving], dtype=np.float64)
    v = np.array([a.v_init for a in moving], dtype=np.float64)
    length = np.array([a.size[0] for a in moving])
    a_max = np.array([a.a_max for a in moving])
    off, start = _shared_offsets(moving) if n else (np.zeros((0, 0)), np.zeros((0, 0)))
    # Allowed speed on a 1 m grid of each agent's arclength, padded into one array for vectorised lookup.
    grid_len = max([int(a.path.length) + 2 for a in moving], default=1)
    v_grid = np.zeros((n, grid_len))
    for i, a in enumerate(moving):
        g = np.arange(grid_len, dtype=np.float64)
        v_grid[i] = np.interp(g, a.path.s, allowed_speed(a.path, a.v_des))
    t_slow = np.array([a.slow_down[0] if a.slow_down else np.inf for a in moving])
    v_slow = np.array([a.slow_down[1] if a.slow_down else np.inf for a in moving])
    stopping = np.zeros(n, dtype=bool)
    # The first stop line of each agent (an agent's path crosses at most one intersection).
    line_s = np.array([a.stop_lines[0][0] if a.stop_lines else np.inf for a in moving])
    group = [a.stop_lines[0][1] if a.stop_lines else "A" for a in moving]
    if signals is not None and n:
        states = {g: signals.state(g, TIMES) for g in ("A", "B")}
        light = np.stack([states[g] for g in group])  # (n, steps)
    else:
        light = np.zeros((n, steps), dtype=np.int8)
    s_hist = np.zeros((n, steps))
    v_hist = np.zeros((n, steps))
    for k in range(steps):
        s_hist[:, k], v_hist[:, k] = s, v
        if k == steps - 1 or n == 0:
            break
        # gap to the nearest agent ahead on a shared lane
        other = s[None, :] + off
        valid = np.isfinite(off) & (s[None, :] >= start) & (other > s[:, None])
        gap = np.where(valid, other - s[:, None] - (length[:, None] + length[None, :]) / 2, np.inf)
        lead = gap.argmin(axis=1) if n > 1 else np.zeros(n, dtype=int)
        gap_min = gap[np.arange(n), lead]
        v_lead = np.where(np.isfinite(gap_min), v[lead], v)
        # stop lines while yellow / red, if the agent can still stop (once stopping, it stays stopped)
        d = line_s - 0.5 - (s + length / 2)
        before = s + length / 2 <= line_s
        green = light[:, k] == GREEN
        stopping = before & ~green & (stopping | (v * v <= 2 * AGENT_MAX_BRAKE * np.maximum(d, 0.01)))
        closer = stopping & (d < gap_min)
        gap_min = np.where(closer, np.maximum(d, 0.01), gap_min)
        v_lead = np.where(closer, 0.0, v_lead)
        v_des = v_grid[np.arange(n), np.clip(s.astype(int), 0, grid_len - 1)]
        v_des = np.where(TIMES[k] >= t_slow, np.minimum(v_des, v_slow), v_des)
        dv = v - v_lead
        s_star = IDM_S0 + np.maximum(0.0, v * IDM_T + v * dv / (2 * np.sqrt(a_max * IDM_B)))
        # Slowing for a lower desired speed is gentle (at most IDM_B); braking for an obstacle may be hard.
        free = np.maximum(1.0 - (v / np.maximum(v_des, 0.1)) ** 4, -IDM_B / a_max)
        inter = np.where(np.isfinite(gap_min), (s_star / np.maximum(gap_min, 0.05)) ** 2, 0.0)
        acc = np.clip(a_max * (free - inter), -8.0, a_max)
        v_new = np.maximum(v + acc * DT, 0.0)
        s = s + 0.5 * (v + v_new) * DT
        v = v_new
    poses = np.zeros((len(agents), steps, 3))
    speeds = np.zeros((len(agents), steps))
    s_all = np.full((len(agents), steps), np.nan)
    m = 0
    for idx, a in enumerate(agents):
        if a.path is None:
            poses[idx] = a.pose[None, :]
        else:
            poses[idx] = a.path.pose_at(s_hist[m])
            speeds[idx] = v_hist[m]
            s_all[idx] = s_hist[m]
            m += 1
    velocities = speeds[..., None] * np.stack([np.cos(poses[..., 2]), np.sin(poses[..., 2])], -1)
    return Tracks(agents, poses, speeds, velocities, s_all)
