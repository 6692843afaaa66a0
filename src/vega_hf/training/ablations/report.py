"""The ablation study's report: ``ablations.md`` (mean +- std over seeds beside the paper's numbers, then the
comparisons) and the loss-curve PNGs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ...eval.bootstrap import mean_std
from .plan import ARM_BY_NAME, ARMS, BASE_ROWS, GROUPS, Arm

ARM_COLUMNS = (("pdm.pdms", "PDMS"), ("pdm.epdms", "EPDMS"), ("instruction.followed", "followed"),
               ("open_loop.ade", "ADE (m)"))


def report_markdown(rows: list[dict], comparisons: list[dict]) -> str:
    """Per group: each arm's mean +- std over seeds beside the paper's numbers; then the comparisons."""
    lines = ["# Ablations on InstructScene-Sim", "", *_definitions(rows, comparisons), ""]
    for group in GROUPS:
        arms = [a for a in ARMS if a.group == group and any(r["arm"] == a.name for r in rows)]
        if group in BASE_ROWS and any(r["arm"] == "wm_plan_end" for r in rows):
            label, paper = BASE_ROWS[group]
            arms = [Arm("wm_plan_end", group, label, paper=paper), *arms]
        if not arms:
            continue
        lines += [f"## {group}", "", "| arm | seeds | " + " | ".join(c for _, c in ARM_COLUMNS) +
                  " | paper PDMS | paper EPDMS |", "|---|---|" + "---|" * (len(ARM_COLUMNS) + 2)]
        for arm in arms:
            mine = [r for r in rows if r["arm"] == arm.name]
            cells = []
            for key, _ in ARM_COLUMNS:
                scale = 1.0 if key.startswith("open_loop") else 100.0
                m, s = mean_std(r.get(key, math.nan) for r in mine)
                cells.append("–" if math.isnan(m) else f"{scale * m:.1f} ± {scale * s:.1f}" if not math.isnan(s)
                             else f"{scale * m:.1f}")
            paper = [str(arm.paper.get(k, "–")) for k in ("pdms", "epdms")]
            lines.append(f"| {arm.label} | {len(mine)} | " + " | ".join(cells + paper) + " |")
        lines.append("")
    lines += ["## Comparisons (b - a, paired bootstrap 95 % interval over the same test examples)", "",
              "| a | b | metric | b - a | 95 % interval | n | paper |", "|---|---|---|---|---|---|---|"]
    for c in comparisons:
        scale = 1.0 if c["metric"] == "ade" else 100.0  # ADE in metres; the scores and rates x 100
        d, lo, hi = (f"{scale * v:+.1f}" if math.isfinite(v) else "–" for v in (c["difference"], c["low"], c["high"]))
        lines.append(f"| {c['a']} | {c['b']} | {c['metric']} | {d} | [{lo}, {hi}] | {c['n']} | {c['paper']} |")
    return "\n".join(lines) + "\n"


def _definitions(rows: list[dict], comparisons: list[dict]) -> list[str]:
    """What the tables' numbers are: budget, test examples, and what "followed" compares."""
    steps = sorted({str(r.get("steps")) for r in rows}) or ["?"]
    n = {c["metric"]: c["n"] for c in comparisons}
    examples = f"the same {n['pdms']} test examples for every run" if "pdms" in n else "the same test examples"
    asked = f" ({n['match_instructed']} of them instructed)" if "match_instructed" in n else ""
    return [f"Each arm trained for {' / '.join(steps)} optimiser steps of 8 samples per seed and evaluated on "
            f"{examples}{asked}, 1 plan each unless N = 6; mean ± std (sample std) over seeds. PDMS / EPDMS: the "
            "NAVSIM v1.1 / v2 PDM scores x 100. **followed** (`match_instructed` in the comparisons): the share of "
            "instructed examples whose plan's rule-based labels (speed, turn, lane change over its 4 s) agree with "
            "the labels the instruction was written from (the ground-truth future's), on the axes the instruction "
            "asks for; default-instruction examples ask for nothing and are not counted. It is not agreement with "
            "the ground truth on every axis. ADE: mean L2 over the 8 planned poses (m)."]


def plot_loss_curves(curves: list[dict], folder: Path) -> dict[str, Path]:
    """PNGs of the loss curves: the history arms (paper Fig. 5) and every trained arm's action loss (how far
    the budget is from convergence). Needs matplotlib; without it nothing is drawn (loss_curves.csv has the data)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed: no loss-curve PNGs (the data is in loss_curves.csv)")
        return {}
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, arms, keys in (("ablation_history_loss", [a.name for a in ARMS if a.group == "history"],
                              ("loss", "action_loss")),
                             ("ablation_loss_curves", [a.name for a in ARMS if not a.trains], ("action_loss",))):
        fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.5), squeeze=False)
        for ax, key in zip(axes[0], keys):
            for arm in arms:
                steps, mean = _mean_curve([c for c in curves if c["arm"] == arm], key)
                if steps:
                    ax.plot(steps, mean, label=ARM_BY_NAME[arm].label)
            ax.set_xlabel("optimiser step")
            ax.set_ylabel(f"{key} (seed mean, running mean of 5 logs)")
            if ax.get_lines():  # no finished training yet: an empty panel, not a legend warning
                ax.legend(fontsize=7)
        fig.tight_layout()
        paths[name] = folder / f"{name}.png"
        fig.savefig(paths[name], dpi=120)
        plt.close(fig)
    return paths


def _mean_curve(rows: list[dict], key: str, window: int = 5):
    """Steps and the mean over seeds of ``key``, smoothed by a centred running mean over ``window`` logged rows
    (each logged loss is one step's batch of 8: noisy)."""
    by_step: dict[int, list[float]] = {}
    for r in rows:
        if isinstance(r.get(key), (int, float)) and math.isfinite(r[key]):
            by_step.setdefault(int(r["step"]), []).append(float(r[key]))
    steps = sorted(by_step)
    mean = np.array([np.mean(by_step[s]) for s in steps])
    half = window // 2
    return steps, [float(mean[max(0, i - half):i + half + 1].mean()) for i in range(len(mean))]
