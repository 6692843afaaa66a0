"""The ablation study's arms, runs and comparisons (issue 20).

An *arm* is one row of a paper table: VegaConfig switches over the base recipe (``recipes/configs/ablation_sim.yaml``),
a training-data fraction, how its plans are chosen (N and the selection), or the VLA baseline. A *run* is
(arm, seed, fraction, budget) with a stable name; its training lives in ``<out>/train/<training name>`` (the
best-of-N arms evaluate the trained models of ``wm_plan_end`` instead of training their own) and its evaluation
in ``<out>/eval/<run name>``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

GROUPS = ("world_model", "planner", "history", "best_of_n", "vla", "data")
MEAN_PRIOR = {"action_prior": "mean"}  # the only prior without interleaved past actions: every history arm's


@dataclass(frozen=True)
class Arm:
    name: str
    group: str
    label: str  # the paper's row name
    model: dict = field(default_factory=dict)  # VegaConfig switches over the base recipe
    fraction: float = 1.0  # of the training scenes
    num_trajectories: int = 1
    select: str = "first"  # first, pdm (the PDM oracle: reads the ground truth) or medoid (the consensus plan)
    trains: str | None = None  # evaluate this arm's trained models instead of training
    kind: str = "vega"  # vega or vla
    seeds: int = 2
    paper: dict = field(default_factory=dict)  # the paper's numbers (PDMS / EPDMS, x 100)


def _wm(name, label, world_model, paper=None):
    return Arm(name, "world_model", label, {"world_model": world_model}, seeds=3, paper=paper or {})


def _hist(length):
    model = {**MEAN_PRIOR, "history_actions": "interleave", "interleave_length": length}
    return Arm(f"hist_{length}", "history", f"interleaved, {length} frames", model)


ARMS = (
    # Table 1 (paper Table "Ablation of future image prediction"; its ablation base is the next-frame model).
    _wm("wm_none", "action only", "none", {"pdms": 51.8, "epdms": 48.9}),
    _wm("wm_next_frame", "next frame", "next_frame", {"pdms": 77.9, "epdms": 76.0}),
    _wm("wm_random_frame", "random frame", "random_frame", {"pdms": 77.3, "epdms": 75.2}),
    _wm("wm_plan_end", "plan end (this repo's default)", "plan_end"),
    # Planner ("Ablation of action expert"); the act expert is wm_plan_end.
    Arm("planner_und", "planner", "use VLM (und)", {"planner_expert": "und"}, paper={"pdms": 77.6, "epdms": 75.7}),
    Arm("planner_gen", "planner", "use diffusion (gen)", {"planner_expert": "gen"}, paper={"pdms": 19.7, "epdms": 19.6}),
    # History (paper Fig. 5: training losses): all four with the mean action prior.
    Arm("hist_none", "history", "not interleaved", {**MEAN_PRIOR, "history_actions": "none"}),
    _hist(2), _hist(4), _hist(6),
    # Best-of-N on wm_plan_end's models (N = 1 is wm_plan_end itself).
    Arm("bon6_oracle", "best_of_n", "N = 6, PDM oracle", num_trajectories=6, select="pdm", trains="wm_plan_end",
        seeds=3, paper={"pdms": 89.8, "epdms": 89.4}),
    Arm("bon6_medoid", "best_of_n", "N = 6, medoid", num_trajectories=6, select="medoid", trains="wm_plan_end",
        seeds=3),
    Arm("vla", "vla", "VLA baseline (Qwen2.5-VL + head)", kind="vla", paper={"pdms": 60.0}),
    Arm("data25_none", "data", "action only, 25 % scenes", {"world_model": "none"}, fraction=0.25),
    Arm("data25_plan_end", "data", "plan end, 25 % scenes", {"world_model": "plan_end"}, fraction=0.25),
)
ARM_BY_NAME = {a.name: a for a in ARMS}
PAPER_FULL = {"pdms": 87.9, "epdms": 86.9}  # the full model (Tables 1-2), trained 200k steps: not an ablation row
# wm_plan_end stands in the planner and best-of-N tables as their base row: (label there, the paper's numbers).
BASE_ROWS = {"planner": ("action expert (= plan end)", {"pdms": 77.9, "epdms": 76.0}),
             "best_of_n": ("N = 1 (= plan end)", PAPER_FULL)}
# (arm a, arm b, what the paper says): the difference is b - a.
COMPARISONS = (
    ("wm_none", "wm_next_frame", "future frame prediction helps (+26.1 PDMS)"),
    ("wm_none", "wm_random_frame", "future frame prediction helps (+25.5 PDMS)"),
    ("wm_none", "wm_plan_end", "future frame prediction helps"),
    ("wm_next_frame", "wm_random_frame", "the choice of frame matters little (-0.6 PDMS)"),
    ("wm_plan_end", "planner_und", "act expert slightly better than the VLM (-0.3 PDMS)"),
    ("wm_plan_end", "planner_gen", "act expert far better than diffusion (-58.2 PDMS)"),
    ("hist_none", "hist_2", "interleaving converges faster, lower loss (Fig. 5)"),
    ("hist_none", "hist_4", "interleaving converges faster, lower loss (Fig. 5)"),
    ("hist_none", "hist_6", "interleaving converges faster, lower loss (Fig. 5)"),
    ("wm_plan_end", "bon6_oracle", "best-of-6 oracle: +1.9 PDMS, +2.5 EPDMS (Tables 1-2)"),
    ("wm_plan_end", "bon6_medoid", "(not in the paper)"),
    ("wm_plan_end", "vla", "the VLA baseline is far worse (~60 PDMS)"),
    ("data25_none", "wm_none", "(not in the paper: 25 -> 100 % scenes)"),
    ("data25_plan_end", "wm_plan_end", "(not in the paper: 25 -> 100 % scenes)"),
)
COMPARED_METRICS = ("pdms", "epdms", "match_instructed", "ade")


@dataclass(frozen=True)
class Run:
    arm: Arm
    seed: int
    steps: int

    @property
    def name(self) -> str:
        return f"{self.arm.name}-f{round(100 * self.arm.fraction)}-s{self.seed}-n{self.steps}"

    @property
    def training(self) -> str:
        """The training folder's name (shared by the arms that evaluate another arm's models)."""
        arm = ARM_BY_NAME[self.arm.trains] if self.arm.trains else self.arm
        return f"{arm.name}-f{round(100 * arm.fraction)}-s{self.seed}-n{self.steps}"


def select_arms(only=()) -> list[Arm]:
    """The arms named in ``only`` (arm or group names; empty: all); unknown names are refused."""
    if not only:
        return list(ARMS)
    unknown = [n for n in only if n not in ARM_BY_NAME and n not in GROUPS]
    if unknown:
        raise ValueError(f"--only: unknown arm(s) {unknown}; arms {sorted(ARM_BY_NAME)}, groups {list(GROUPS)}")
    return [a for a in ARMS if a.name in only or a.group in only]


def plan_runs(steps: int, seeds: int | None = None, only=()) -> list[Run]:
    """Every run of the study (or of the arms in ``only``), in order; ``seeds`` overrides each arm's count."""
    return [Run(arm, seed, steps) for arm in select_arms(only) for seed in range(seeds or arm.seeds)]


def describe(runs: list[Run]) -> str:
    """The dry-run listing: one line per run, then the comparisons."""
    lines = [f"{len(runs)} runs ({len({r.training for r in runs})} trainings):"]
    for r in runs:
        a = r.arm
        shared = f"  [evaluates {r.training}]" if a.trains else ""
        lines.append(f"  {r.name:34s} {a.group:12s} {a.label:34s} seed {r.seed}  fraction {a.fraction:.2f}  "
                     f"steps {r.steps}  N={a.num_trajectories} {a.select}{shared}")
    lines.append(f"{len(COMPARISONS)} comparisons (paired bootstrap of b - a on the same test examples, "
                 f"metrics {', '.join(COMPARED_METRICS)}):")
    lines += [f"  {a} vs {b}: {note}" for a, b, note in COMPARISONS]
    return "\n".join(lines)
