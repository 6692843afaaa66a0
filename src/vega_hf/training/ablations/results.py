"""Gathering the ablation study's finished runs.

:func:`gather` writes ``results.csv`` (one row per run: arm, seed, fraction, steps, every metric),
``comparisons.csv`` (per comparison the paper makes, the paired bootstrap of the difference on the same test
examples, :mod:`vega_hf.eval.bootstrap`), ``ablations.md`` (mean +- std over seeds beside the paper's numbers,
:mod:`.report`), ``loss_curves.csv`` and, with matplotlib, the loss-curve PNGs.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

from ...eval.bootstrap import paired_bootstrap
from .plan import COMPARED_METRICS, COMPARISONS, Run
from .report import plot_loss_curves, report_markdown

if TYPE_CHECKING:
    from .study import StudySettings


def _flatten(prefix: str, value, out: dict) -> None:
    """Numbers of a nested summary as ``section.key`` columns (per-intent breakdowns left out)."""
    if isinstance(value, dict):
        for k, v in value.items():
            if k != "per_intent":
                _flatten(f"{prefix}{k}.", v, out)
    elif value is None or (isinstance(value, (int, float)) and not isinstance(value, bool)):
        out[prefix.rstrip(".")] = math.nan if value is None else value


def run_row(run: Run, settings: StudySettings) -> dict | None:
    """The results.csv row of a finished run (None when it is not finished)."""
    path = settings.out / "eval" / run.name / "summary.json"
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    train = settings.out / "train" / run.training
    log = _read_log(train / "train_log.jsonl")
    last = log[-1] if log else {}
    seconds = train / "study_seconds.json"
    row = {"run": run.name, "arm": run.arm.name, "group": run.arm.group, "label": run.arm.label, "seed": run.seed,
           "fraction": run.arm.fraction, "steps": run.steps, "kind": run.arm.kind,
           "num_trajectories": run.arm.num_trajectories, "select": run.arm.select,
           "train_seconds": json.loads(seconds.read_text())["seconds"] if seconds.is_file() else math.nan,
           "eval_seconds": data["meta"].get("seconds", math.nan),
           **{f"final_{k}": last.get(k, math.nan) for k in ("loss", "action_loss", "image_loss")}}
    _flatten("", data["methods"]["model"], row)
    return row


def _read_log(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _value(text: str) -> float:
    """A per_example.csv cell as a number (True / False -> 1 / 0, empty -> NaN)."""
    if text in ("True", "False"):
        return float(text == "True")
    try:
        return float(text)
    except ValueError:
        return math.nan


def per_example(run: Run, settings: StudySettings, metric: str) -> dict[str, float]:
    """token -> the metric of the run's chosen plan on that test example."""
    path = settings.out / "eval" / run.name / "per_example.csv"
    with open(path, encoding="utf-8") as f:
        return {r["token"]: _value(r.get(metric, "")) for r in csv.DictReader(f)}


def compare(settings: StudySettings, runs: list[Run], num_resamples: int = 10_000) -> list[dict]:
    """The paired bootstrap of every comparison whose two arms have finished runs, per compared metric."""
    done = {r.name for r in runs if (settings.out / "eval" / r.name / "summary.json").is_file()}
    by_arm: dict[str, list[Run]] = {}
    for r in runs:
        if r.name in done:
            by_arm.setdefault(r.arm.name, []).append(r)
    rows = []
    for a, b, note in COMPARISONS:
        if a not in by_arm or b not in by_arm:
            continue
        for metric in COMPARED_METRICS:
            va = [per_example(r, settings, metric) for r in by_arm[a]]
            vb = [per_example(r, settings, metric) for r in by_arm[b]]
            tokens = sorted(set.intersection(*(set(v) for v in va + vb)))
            res = paired_bootstrap([[v[t] for t in tokens] for v in va], [[v[t] for t in tokens] for v in vb],
                                   num_resamples=num_resamples)
            rows.append({"a": a, "b": b, "metric": metric, "difference": res.difference, "low": res.low,
                         "high": res.high, "n": res.n, "seeds_a": len(va), "seeds_b": len(vb),
                         "significant": res.significant, "paper": note})
    return rows


def gather(settings: StudySettings, runs: list[Run]) -> dict[str, Path]:
    """Write results.csv, comparisons.csv, loss_curves.csv, ablations.md and (with matplotlib) the plots."""
    from ...eval.tables import rows_to_csv
    from ...utils.io import atomic_write_text

    out = settings.out
    rows = [row for r in runs if (row := run_row(r, settings)) is not None]
    comparisons = compare(settings, runs, num_resamples=200 if settings.smoke else 10_000)
    curves = [{"training": r.training, "arm": r.arm.name, "seed": r.seed, **{k: e.get(k, math.nan) for k in
               ("step", "loss", "action_loss", "image_loss")}}
              for r in {r.training: r for r in runs if not r.arm.trains}.values()
              for e in _read_log(out / "train" / r.training / "train_log.jsonl")]
    paths = {"results": out / "results.csv", "comparisons": out / "comparisons.csv",
             "curves": out / "loss_curves.csv", "markdown": out / "ablations.md"}
    for key, data in (("results", rows), ("comparisons", comparisons), ("curves", curves)):
        atomic_write_text(paths[key], rows_to_csv(data) if data else "")
    atomic_write_text(paths["markdown"], report_markdown(rows, comparisons))
    paths.update(plot_loss_curves(curves, out / "plots"))
    return paths
