"""The evaluation runner, results tables and the CLI, on hand-built examples with the baselines."""

import csv
import dataclasses
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from vega_hf.data.instructions import DEFAULT_INSTRUCTION, classify_trajectory
from vega_hf.commands import evaluate as cli
from vega_hf.eval.baselines import (PipelinePlanner, constant_velocity_planner, example_past_actions,
                                     expert_planner, pipeline_past_actions)
from vega_hf.eval.runner import EvalConfig, Method, evaluate
from vega_hf.eval.tables import rows_to_csv, summary_to_markdown, write_results
from vega_hf.eval.testing import accelerating_plan, constant_speed_plan, history_at_speed, object_track, straight_road


def make_example(scene, future, instruction, intent="keep_lane", token=None, speed=10.0):
    """A row of the example schema (no images: the baselines do not look at them)."""
    t = np.arange(9, 11) * 0.5
    tail = np.stack([future[-1, 0] + (future[-1, 0] - future[-2, 0]) * (t - 4.0) / 0.5, np.full(2, future[-1, 1]),
                     np.full(2, future[-1, 2])], -1)
    poses = np.concatenate([history_at_speed(speed), future, tail])
    labels = classify_trajectory(poses, (speed, 0.0)).as_dict()
    return {
        "token": token or scene.token, "scene_id": "hand", "history_images": [], "future_images": [],
        "poses": poses.tolist(), "instruction": instruction, "instruction_source": "sim", "labels": labels,
        "intent": intent, "ego_status": {"velocity": [speed, 0.0], "acceleration": [0.0, 0.0],
                                         "driving_command": [0, 1, 0, 0]},
        "camera": {}, "geometry": scene.to_json(),
    }


@pytest.fixture(scope="module")
def examples():
    free = straight_road(token="free")
    # The stop intent's route: same lanes, the stopping expert as its reference plan (as the sim exports).
    free.routes["stop"] = dataclasses.replace(free.routes["default"], reference_plan=accelerating_plan(10.0, -3.0))
    blocked = straight_road(objects=[object_track("car", "vehicle", 30.0, 0.0)], token="blocked",
                            reference_plan=accelerating_plan(10.0, -3.0))
    return [
        make_example(free, constant_speed_plan(10.0), "Keep a steady speed and go straight."),
        make_example(free, accelerating_plan(10.0, -3.0), "Come to a stop.", intent="stop"),
        make_example(blocked, accelerating_plan(10.0, -3.0), "Stop behind the car.", intent="stop"),
    ]


def test_expert_and_constant_velocity_rows(examples):
    methods = [Method("expert", expert_planner), Method("constant_velocity", constant_velocity_planner)]
    res = evaluate(examples, methods, EvalConfig(progress=False, batch_size=2))
    assert len(res.rows) == 6
    expert = res.summary["expert"]
    assert expert["pdm"]["pdms"] == 1.0 and expert["open_loop"]["ade"] == 0.0
    assert expert["instruction"]["all"] == 1.0 and expert["instruction"]["followed"] == 1.0
    cv = res.summary["constant_velocity"]
    cv_rows = [r for r in res.rows if r["method"] == "constant_velocity"]
    assert [r["nc"] for r in cv_rows] == [1.0, 1.0, 0.0]  # drives into the parked car of scene 3
    assert cv["pdm"]["pdms"] < expert["pdm"]["pdms"]
    assert cv["instruction"]["speed"] == pytest.approx(1 / 3)  # never stops
    # Sim phrases: keep_lane asks only for the lane (kept), stop for the speed too (missed twice).
    assert [r["instructed_axes"] for r in cv_rows] == ["lane_change", "speed+lane_change", "speed+lane_change"]
    assert [r["match_instructed"] for r in cv_rows] == [1.0, 0.0, 0.0]
    assert cv["instruction"]["followed"] == pytest.approx(1 / 3) and cv["instruction"]["n_followed"] == 3
    assert cv["diversity"]["scenes"] == 1 and cv["diversity"]["pairwise_ade"] == 0.0  # ignores instructions
    assert expert["diversity"]["pairwise_ade"] > 1.0


def test_default_instruction_method_and_best_of_n(examples):
    seen = []

    def planner(batch, texts, n):  # N candidates: a stop and two constant-speed plans; reports its choice
        seen.extend(texts)
        plans = np.stack([accelerating_plan(10.0, -3.0), constant_speed_plan(10.0), constant_speed_plan(12.0)])
        return np.repeat(plans[None], len(batch), 0), np.full(len(batch), 2)

    methods = [Method("m", planner, "given", 3), Method("m_default", planner, "default", 3)]
    first = evaluate(examples, methods, EvalConfig(progress=False))
    assert seen[:3] == [ex["instruction"] for ex in examples] and seen[3:] == [DEFAULT_INSTRUCTION] * 3
    assert {r["selected_index"] for r in first.rows} == {2} and {r["selection"] for r in first.rows} == {"planner"}
    best = evaluate(examples, methods[:1], EvalConfig(select="pdm", progress=False))
    rows = best.rows
    assert [r["selection"] for r in rows] == ["best_of_n_pdms"] * 3
    assert rows[2]["selected_index"] == 0 and rows[2]["nc"] == 1.0  # stopping avoids the parked car
    assert best.summary["m"]["pdm"]["pdms"] >= first.summary["m"]["pdm"]["pdms"]
    assert "best-of-N" not in summary_to_markdown(first.summary)
    assert "oracle" in summary_to_markdown(best.summary)


def test_examples_without_geometry_are_not_scored(examples):
    ex = dict(examples[0], geometry="")
    res = evaluate([ex], [Method("expert", expert_planner)], EvalConfig(progress=False))
    assert math.isnan(res.rows[0]["pdms"]) and res.summary["expert"]["n_scored"] == 0
    assert res.rows[0]["match_all"] == 1.0


def test_default_instruction_examples_are_not_counted_as_instruction_following(examples):
    default = dict(examples[0], instruction=DEFAULT_INSTRUCTION, instruction_source="default")
    told = dict(examples[1], instruction_source="rule_based")  # a sentence: all three axes
    methods = [Method("cv", constant_velocity_planner), Method("cv_default", constant_velocity_planner, "default")]
    res = evaluate([default, told], methods, EvalConfig(progress=False))
    rows = [r for r in res.rows if r["method"] == "cv_default"]
    assert [r["instructed_axes"] for r in rows] == ["", "speed+turn+lane_change"]  # the example's, not the method's
    assert math.isnan(rows[0]["match_instructed"]) and rows[0]["match_all"] == 1.0
    for name in ("cv", "cv_default"):
        ins = res.summary[name]["instruction"]
        assert ins["n_followed"] == 1 and ins["followed"] == 0.0 and ins["all"] == 0.5


def test_bad_planner_output_and_config_raise(examples):
    with pytest.raises(ValueError, match="planner 'bad'"):
        evaluate(examples, [Method("bad", lambda b, t, n: np.zeros((len(b), 8, 3)))], EvalConfig(progress=False))
    with pytest.raises(ValueError, match="select"):
        EvalConfig(select="best")
    with pytest.raises(ValueError, match="instructions"):
        Method("x", expert_planner, instructions="none")
    with pytest.raises(ValueError, match="unique"):
        evaluate(examples, [Method("a", expert_planner), Method("a", expert_planner)])


def test_tables_round_trip(tmp_path, examples):
    res = evaluate(examples, [Method("expert", expert_planner), Method("cv", constant_velocity_planner)],
                   EvalConfig(progress=False))
    paths = write_results(tmp_path / "out", res.rows, res.summary, {"dataset": "hand"})
    with open(paths["csv"]) as f:
        table = list(csv.DictReader(f))
    assert len(table) == 6 and float(table[0]["pdms"]) == res.rows[0]["pdms"]
    assert table[0]["ec"] == ""  # NaN -> empty cell
    summary = json.loads(paths["json"].read_text())
    assert summary["methods"]["expert"]["pdm"]["ec"] is None and summary["meta"]["dataset"] == "hand"
    md = paths["markdown"].read_text()
    assert "| expert | first | 3 | 100.0 |" in md and "| cv |" in md
    assert "| expert | 100.0 (3) | 100.0 |" in md  # instruction followed (n), then all axes
    assert not list((tmp_path / "out").glob(".*.tmp"))  # no temporary file left behind
    assert rows_to_csv([{"a": 1.0}, {"a": 2.0, "b": "x"}]).splitlines() == ["a,b", "1.0,", "2.0,x"]


def test_pipeline_planner_adapter_passes_the_protocol(examples):
    calls = []

    class FakePipe:  # records what a VegaPipeline would receive; returns torch-like outputs
        def __call__(self, images, instruction, num_trajectories, generator, **kw):
            calls.append((len(images), list(instruction), num_trajectories, generator.initial_seed()))
            traj = np.zeros((len(images), num_trajectories, 8, 3))
            return SimpleNamespace(trajectories=traj, selected_index=np.zeros(len(images), dtype=int))

    planner = PipelinePlanner(FakePipe(), seed=5)
    plans, selected = planner(examples[:2], ["a", "b"], 4)
    assert plans.shape == (2, 4, 8, 3) and selected.tolist() == [0, 0]
    planner(examples[:1], ["c"], 4)
    assert calls == [(2, ["a", "b"], 4, 5), (1, ["c"], 4, 6)]


def test_cli_runs_baselines_on_a_saved_dataset(tmp_path, examples):
    import datasets

    ds = datasets.Dataset.from_list([{k: v for k, v in ex.items() if k not in ("history_images", "future_images",
                                                                             "camera")} for ex in examples])
    ds.save_to_disk(str(tmp_path / "ds"))
    from vega_hf.commands.cli import main

    rc = main(["evaluate", "--dataset", str(tmp_path / "ds"), "--baselines", "expert,constant_velocity",
               "--output", str(tmp_path / "out"), "--no-progress"])
    assert rc == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["methods"]["expert"]["pdm"]["pdms"] == 1.0
    assert summary["methods"]["constant_velocity"]["n"] == 3
    with pytest.raises(ValueError, match="baselines"):
        cli.build_methods(SimpleNamespace(baselines="oracle", seed=0, num_trajectories=1))
    with pytest.raises(ValueError, match="dataset"):
        cli.load_examples(str(tmp_path / "missing"), "test")


def test_pipeline_planner_gives_interleaved_models_their_past_actions(examples):
    seen = []

    class FakePipe:  # a pipeline whose model was trained with interleaved past actions
        model = SimpleNamespace(config=SimpleNamespace(history_actions="interleave"))

        def __call__(self, images, instruction, num_trajectories, generator, past_actions=None, **kw):
            seen.append(past_actions)
            return SimpleNamespace(trajectories=np.zeros((len(images), num_trajectories, 8, 3)))

    ex = dict(examples[0])
    poses = np.array(ex["poses"], dtype=np.float64)
    # History (heading -0.1 rad): 4 m along world x, a step that turns to heading 0, then 1 m straight ahead.
    poses[:4] = [[-9.0, -0.5, -0.1], [-5.0, -0.5, -0.1], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    ex["poses"] = poses.tolist()
    PipelinePlanner(FakePipe())([ex], ["go"], 1)
    c, s = np.cos(-0.1), np.sin(-0.1)  # deltas are in the earlier pose's frame (rotate world by -heading)
    expected = [[c * 4.0, -s * 4.0, 0.0], [c * 4.0 + s * 0.5, -s * 4.0 + c * 0.5, 0.1], [1.0, 0.0, 0.0]]
    assert seen[0].shape == (1, 3, 3)
    np.testing.assert_allclose(seen[0][0], expected, atol=1e-12)
    assert example_past_actions(ex).shape == (3, 3)
    assert pipeline_past_actions(SimpleNamespace(model=SimpleNamespace(
        config=SimpleNamespace(history_actions="none"))), [ex]) is None


def test_cli_takes_the_pipeline_folders_planning_settings(tmp_path, data_path):
    import torch

    from vega_hf.commands.cli import main
    from vega_hf.commands.plan import random_tiny_pipeline
    from vega_hf.pipelines.vega.guidance import medoid_index
    from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline

    tiny = random_tiny_pipeline()
    sampling = {"num_trajectories": 3, "select": "medoid", "num_inference_steps": 3}
    VegaPipeline(**tiny.components, sampling=sampling).save_pretrained(tmp_path / "pipe")
    args = ["evaluate", "--pipeline", str(tmp_path / "pipe"), "--dataset", data_path, "--split", "train",
            "--max-examples", "2", "--baselines", "", "--no-progress", "--device", "cpu"]
    assert main(args + ["--output", str(tmp_path / "own")]) == 0
    own = json.loads((tmp_path / "own" / "summary.json").read_text())
    assert own["meta"]["num_trajectories"] == own["methods"]["vega"]["num_trajectories"] == 3
    assert own["meta"]["sampling"]["select"] == "medoid" and own["methods"]["vega"]["selection"] == "planner"
    # The chosen index is the medoid of the 3 plans the pipeline gives for the same call (seed 0, batch of 2).
    rows = list(csv.DictReader((tmp_path / "own" / "per_example.csv").read_text().splitlines()))
    ds = cli.load_examples(data_path, "train", None, 2)
    ex = [ds[i] for i in range(2)]
    tiny.set_progress_bar_config(disable=True)
    out = tiny([list(e["history_images"]) for e in ex], [e["instruction"] for e in ex], num_trajectories=3,
               num_inference_steps=3, generator=torch.Generator().manual_seed(0))
    assert [int(r["selected_index"]) for r in rows] == [medoid_index(t) for t in out.trajectories]
    assert main(args + ["--num-trajectories", "1", "--output", str(tmp_path / "one")]) == 0  # the flag wins
    assert json.loads((tmp_path / "one" / "summary.json").read_text())["methods"]["vega"]["num_trajectories"] == 1


def test_a_batch_plans_with_the_noise_of_its_index_whoever_runs_it(examples):
    """Sharded / resumed runs evaluate batch i alone: its noise must be what one pass gives batch i."""
    import torch

    from vega_hf.eval.runner import evaluate_batch, summarise

    class NoisyPipe:  # plans = noise from the generator, so a wrong seed changes the rows
        def __call__(self, images, instruction, num_trajectories, generator, **kw):
            noise = torch.randn(len(images), num_trajectories, 8, 3, generator=generator).numpy()
            return SimpleNamespace(trajectories=np.cumsum(np.abs(noise), axis=2), selected_index=None)

    def methods():
        planner = PipelinePlanner(NoisyPipe(), seed=3)  # shared by both methods, as the CLI builds them
        return [Method("vega", planner, "given", 2), Method("vega_default", planner, "default", 2)]

    config = EvalConfig(batch_size=1, progress=False)
    whole = evaluate(examples, methods(), config)
    alone = [evaluate_batch([examples[i]], methods(), config, index=i) for i in (2, 0, 1)]  # any order, fresh
    assert rows_to_csv(summarise(methods(), alone, config).rows) == rows_to_csv(whole.rows)
