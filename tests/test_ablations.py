"""The ablation study's machinery (issue 20, acceptance 2): the dry run lists every run with the seed counts the
issue asks for; a smoke run of every arm finishes and writes its results row; a rerun skips finished runs; an
interrupted training resumes; the paired bootstrap against hand-computed cases."""

import contextlib
import importlib.util
import io
import math
from pathlib import Path

import numpy as np
import pytest

from vega_hf.eval.bootstrap import mean_std, paired_bootstrap, seed_average
from vega_hf.training import ablations as A

ROOT = Path(__file__).resolve().parent.parent


def _cli():
    spec = importlib.util.spec_from_file_location("ablations_cli", ROOT / "recipes" / "ablations.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _settings(out, **kw):
    return A.StudySettings(out=Path(out), recipe=ROOT / "recipes" / "configs" / "ablation_sim.yaml", steps=1,
                           seeds=1, smoke=True, recipes_dir=ROOT / "recipes", **kw)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """One smoke run of every arm (1 step, 1 test example with 2 sampling steps), shared by the tests below."""
    settings = _settings(tmp_path_factory.mktemp("ablations"))
    return settings, A.run_study(settings, log=lambda *_: None)


def test_dry_run_lists_every_run_and_touches_nothing(tmp_path):
    out = tmp_path / "never"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert _cli().main(["--dry-run", "--out", str(out)]) == 0
    text = buf.getvalue()
    assert not out.exists()
    for arm in A.ARMS:
        seeds = [line for line in text.splitlines() if line.strip().startswith(f"{arm.name}-")]
        assert len(seeds) == arm.seeds, arm.name
        assert arm.seeds >= (3 if arm.group in ("world_model", "best_of_n") else 2)
    assert f"{len(A.COMPARISONS)} comparisons" in text and "wm_plan_end vs vla" in text
    runs = A.plan_runs(600)
    assert len({r.name for r in runs}) == len(runs)  # stable, distinct names
    assert {r.training for r in runs if r.arm.trains} <= {r.name.replace(r.arm.name, "wm_plan_end") for r in runs}
    shards = [A.shard_runs(runs, i, 2) for i in range(2)]  # a partition; a training never on two shards
    assert sorted(r.name for s in shards for r in s) == sorted(r.name for r in runs)
    assert not {r.training for r in shards[0]} & {r.training for r in shards[1]}


def test_smoke_run_of_every_arm_writes_its_row(smoke):
    settings, status = smoke
    assert set(status.values()) == {"done"} and len(status) == len(A.ARMS)
    import csv

    with open(settings.out / "results.csv", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert sorted(r["arm"] for r in rows) == sorted(a.name for a in A.ARMS)
    for row in rows:
        assert row["steps"] == "1" and row["seed"] == "0"
        assert {"pdm.pdms", "pdm.epdms", "instruction.followed", "open_loop.ade", "final_loss"} <= set(row)
        assert math.isfinite(float(row["open_loop.ade"]))  # synthetic rows have no geometry: PDMS is empty
    assert {r["fraction"] for r in rows} == {"1.0", "0.25"}
    markdown = (settings.out / "ablations.md").read_text()
    assert "| action only | 1 |" in markdown and "51.8" in markdown and "wm_plan_end | vla" in markdown
    assert "1 optimiser steps" in markdown and "the labels the instruction was written from" in markdown  # defined
    assert (settings.out / "comparisons.csv").read_text().count("\n") == 1 + 4 * len(A.COMPARISONS)


def test_loss_curve_plots_are_drawn(smoke):
    """The history arms' curves (the paper's Fig. 5) and every trained arm's action loss, as PNGs."""
    pytest.importorskip("matplotlib")  # the `study` and `test` extras install it
    settings, _ = smoke
    for name in ("ablation_history_loss", "ablation_loss_curves"):
        png = settings.out / "plots" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png


def test_rerun_skips_finished_runs(smoke):
    settings, _ = smoke
    files = [p for p in (settings.out / "train").rglob("*") if p.is_file()]
    files += [p for p in (settings.out / "eval").rglob("*") if p.is_file()]
    before = {p: p.stat().st_mtime_ns for p in files}
    status = A.run_study(settings, log=lambda *_: None)
    assert set(status.values()) == {"skipped"}
    assert {p: p.stat().st_mtime_ns for p in files} == before  # nothing retrained or re-evaluated


def test_interrupted_training_resumes(tmp_path):
    settings = _settings(tmp_path, only=("wm_none",))
    settings.steps = 2
    stops = []
    status = A.run_study(settings, should_stop=lambda step: stops.append(step) or step == 1, log=lambda *_: None)
    assert status == {"wm_none-f100-s0-n2": "interrupted"}
    train = tmp_path / "train" / "wm_none-f100-s0-n2"
    assert list(train.glob("checkpoint*")) and not (train / "pipeline").exists()
    status = A.run_study(settings, log=lambda *_: None)
    assert status == {"wm_none-f100-s0-n2": "done"}
    steps = [row["step"] for row in A._read_log(train / "train_log.jsonl")]
    assert steps == [1, 2]  # step 1 was not trained again: the second run resumed from its checkpoint


def test_paired_bootstrap_hand_computed():
    # d = b - a = (0, 1): a resample of 2 has mean 0, 0.5 or 1 with probability 1/4, 1/2, 1/4, so the 2.5th and
    # 97.5th percentiles of the resampled means are 0 and 1 and the difference is 0.5.
    res = paired_bootstrap([1.0, 2.0], [1.0, 3.0], num_resamples=4000, seed=0)
    assert (res.difference, res.low, res.high, res.n) == (0.5, 0.0, 1.0, 2) and not res.significant
    # Seeds are averaged first (a = (1, 2, NaN)); the NaN pair is dropped; a constant difference (2, 2) has a
    # zero-width interval.
    res = paired_bootstrap([[0.0, 1.0, np.nan], [2.0, 3.0, np.nan]], [3.0, 4.0, 9.0])
    assert (res.difference, res.low, res.high, res.n) == (2.0, 2.0, 2.0, 2) and res.significant
    np.testing.assert_array_equal(seed_average([[0.0, np.nan], [2.0, np.nan]]), [1.0, np.nan])
    assert paired_bootstrap([1, 2, 4], [2, 2, 9], seed=3) == paired_bootstrap([1, 2, 4], [2, 2, 9], seed=3)
    assert mean_std([1.0, 2.0, 3.0]) == (2.0, 1.0)
    assert math.isnan(mean_std([4.0])[1]) and mean_std([4.0])[0] == 4.0
