"""``--ray-address`` on a real local Ray cluster (started once for this module, 2 CPUs, 127.0.0.1, no dashboard).

Rule-based annotation, ``evaluate`` and the InstructScene build on 1 and 2 workers write what one process
writes, byte for byte; an ``evaluate`` task and a VLM actor SIGKILLed mid-run are restarted and their shard
retried, with nothing written twice or lost; interrupted runs resume to the file an uninterrupted run writes.
``annotate vlm --ray-address`` runs here with a model-free worker; the same with a tiny random Qwen2.5-VL, and
``evaluate`` with the embedded pipeline on 2 actors, are ``slow`` (actors importing transformers / diffusers).
"""

import argparse
import builtins
import json
import os
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from test_ray_helpers import FakeCLIVLMWorker, SlowFirstWorker, fake_records, kill_once, warm_worker  # noqa: E402
from test_navsim_reader import SPLIT, build_log  # noqa: E402
from test_vlm_annotate import save_tiny_qwen2_5_vl  # noqa: E402
from vega_hf.commands.cli import main as cli  # noqa: E402
from vega_hf.commands.evaluate_ray import EvalWorker  # noqa: E402

TESTS = Path(__file__).resolve().parent
# One cluster at a time: under pytest-xdist (--dist loadgroup) every test of this module runs on one worker.
pytestmark = pytest.mark.xdist_group("ray")


@pytest.fixture(scope="module", autouse=True)
def ray_cluster(tmp_path_factory):
    # Workers are new processes: they find the package (and this module, for the killing workers below) on
    # PYTHONPATH, and run torch with one thread as this process does.
    src = str(TESTS.parent / "src")
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([src, str(TESTS)] + ([old] if old else []))
    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False,
             _temp_dir=str(tmp_path_factory.mktemp("ray")), configure_logging=False,
             # Idle pooled workers are kept: otherwise Ray kills them while the actors below hold both CPUs,
             # and every later task-mode command waits for new processes importing torch and datasets again.
             _system_config={"kill_idle_workers_interval_ms": 0})
    print_before = builtins.print  # ray.init swaps in its own print (tqdm_ray); later modules expect the real one
    # The 2 pooled task workers (processes reused by every task-mode command below) import torch, datasets and
    # the commands' modules now, side by side on the 2 cores, instead of one after the other on first use.
    warm = ray.remote(warm_worker).options(num_cpus=1)
    assert len(set(ray.get([warm.remote(0.2) for _ in range(2)]))) == 2
    yield
    ray.shutdown()
    builtins.print = print_before
    if old is None:
        os.environ.pop("PYTHONPATH")
    else:
        os.environ["PYTHONPATH"] = old


class KillingEvalWorker(EvalWorker):
    """Dies on batch 1, once (the marker sits beside the run's output folder)."""

    def run(self, shard):
        if shard[0] == 1:
            kill_once(Path(self.output + ".killed"))
        return super().run(shard)


@pytest.fixture(scope="module")
def navsim_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("navsim")
    for k, n in enumerate((16, 18, 15)):  # 3 + 5 + 2 scenes in 3 logs
        build_log(root, f"log_{k}", n=n, seed=k)
    return root


def test_results_come_back_in_shard_order_whatever_finishes_first():
    from vega_hf.distributed import ordered_map

    for actors in (False, True):
        got = list(ordered_map(SlowFirstWorker, (5,), range(5), address="auto", num_workers=2, actors=actors))
        assert got == [(i, i * i) for i in range(5)]


# -- rule-based ------------------------------------------------------------------------------------------------


def _rule_based(root, out, *extra):
    assert cli(["annotate", "rule-based", "--navsim-root", str(root), "--split", SPLIT, "--out", str(out),
                "--no-progress", *extra]) == 0
    return out.read_bytes()


def test_rule_based_on_1_and_2_workers_equals_one_process(navsim_root, tmp_path):
    single = _rule_based(navsim_root, tmp_path / "single.jsonl")
    assert single.count(b"\n") == 10
    for n in ("1", "2"):
        ray_out = _rule_based(navsim_root, tmp_path / f"ray{n}.jsonl", "--ray-address", "auto", "--num-workers", n)
        assert ray_out == single
    cut = _rule_based(navsim_root, tmp_path / "cut.jsonl", "--max-scenes", "4")
    assert _rule_based(navsim_root, tmp_path / "cut2.jsonl", "--max-scenes", "4", "--ray-address", "auto",
                       "--num-workers", "2") == cut == b"".join(single.splitlines(keepends=True)[:4])


def test_num_workers_without_ray_address_is_refused(navsim_root, tmp_path, capsys):
    assert cli(["annotate", "rule-based", "--navsim-root", str(navsim_root), "--split", SPLIT, "--out",
                str(tmp_path / "x.jsonl"), "--num-workers", "2"]) == 2
    assert "--num-workers" in capsys.readouterr().err


# -- VLM ---------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def vlm_args(tmp_path_factory, navsim_root):
    import yaml

    from vega_hf.data.vlm_annotate import PROMPTS_DIR

    data = yaml.safe_load((PROMPTS_DIR / "vlm_v1.yaml").read_text())
    data["generation"] = {"stage1_max_new_tokens": 4, "stage2_max_new_tokens": 4, "do_sample": False}
    prompts = tmp_path_factory.mktemp("prompts") / "fast.yaml"
    prompts.write_text(yaml.safe_dump(data))
    model = save_tiny_qwen2_5_vl(tmp_path_factory.mktemp("tiny_vlm"))
    return ["annotate", "vlm", "--navsim-root", str(navsim_root), "--split", SPLIT, "--model", str(model),
            "--prompts", str(prompts), "--image-size", "56x28", "--batch-size", "2", "--dtype", "float32",
            "--no-progress"]


@pytest.fixture(scope="module")
def vlm_single(vlm_args, tmp_path_factory):
    out = tmp_path_factory.mktemp("vlm") / "single.jsonl"
    assert cli(vlm_args + ["--out", str(out)]) == 0
    return out.read_bytes()


def _tokens(data: bytes) -> list[str]:
    return [json.loads(line)["token"] for line in data.splitlines()]


@pytest.mark.slow  # 15-20 s: actors import transformers; the next test covers 2 workers on the same model
def test_vlm_on_1_worker_equals_one_process(vlm_args, vlm_single, tmp_path):
    assert len(_tokens(vlm_single)) == 10
    out = tmp_path / "ray1.jsonl"
    assert cli(vlm_args + ["--out", str(out), "--ray-address", "auto", "--num-workers", "1"]) == 0
    assert out.read_bytes() == vlm_single


@pytest.mark.slow  # 25-35 s: 2 actors import transformers; the next test runs the same command with a light worker
def test_vlm_interrupted_run_resumes_on_2_workers(vlm_args, vlm_single, tmp_path):
    assert len(_tokens(vlm_single)) == 10
    out = tmp_path / "resumed.jsonl"
    # An interrupted run: one batch done, then a torn half line of the second.
    out.write_bytes(b"".join(vlm_single.splitlines(keepends=True)[:2]) + vlm_single.splitlines()[2][:30])
    assert cli(vlm_args + ["--out", str(out), "--ray-address", "auto", "--num-workers", "2"]) == 0
    assert out.read_bytes() == vlm_single  # resumed on 2 workers: the single-process file exactly


def test_vlm_command_on_ray_resumes_and_survives_a_killed_actor(navsim_root, tmp_path, monkeypatch):
    """``annotate vlm --ray-address`` end to end with a model-free worker: an interrupted file (one batch and a
    torn line) is finished on 2 actors, one of them SIGKILLed on its second batch and restarted."""
    import vega_hf.data.vlm_annotate as vlm
    from vega_hf.data.navsim import NavsimReader

    reader = NavsimReader(navsim_root, SPLIT, camera_frames=vlm.VLM_CAMERA_FRAMES)
    scenes = [vlm.VLMScene.from_navsim(s) for s in reader]
    single = tmp_path / "single.jsonl"
    vlm.annotate_scenes(scenes, single, None, batch_size=2, progress=False,
                        run_batches=lambda batches: (fake_records(b) for b in batches))
    reference = single.read_bytes()
    prompts = tmp_path / "prompts.yaml"  # only its folder is used: the fake worker's kill marker goes there
    monkeypatch.setattr(vlm, "VLMWorker", FakeCLIVLMWorker)  # what the Ray path sends to its actors
    out = tmp_path / "resumed.jsonl"
    out.write_bytes(b"".join(reference.splitlines(keepends=True)[:2]) + reference.splitlines()[2][:30])
    assert cli(["annotate", "vlm", "--navsim-root", str(navsim_root), "--split", SPLIT, "--model", "no-model",
                "--prompts", str(prompts), "--batch-size", "2", "--out", str(out), "--no-progress",
                "--ray-address", "auto", "--num-workers", "2"]) == 0
    assert (tmp_path / "killed").exists()  # an actor really died (SIGKILL), and was restarted
    assert out.read_bytes() == reference  # nothing lost, nothing twice, the same order


# -- InstructScene build (before evaluate's kill: the killed worker's replacement process starts cold) -------------


def _build(root, out, *extra):
    assert cli(["instructscene", "build", "--data-dir", str(root), "--config", "custom", "--split", SPLIT,
                "--scene-filter", str(root / "tokens.txt"), "--instruction-source", "rule_based",
                "--image-size", "32x18", "--out", str(out), "--no-progress", *extra]) == 0
    return {p.name: p.read_bytes() for p in sorted((out / "data").iterdir())}


def test_instructscene_build_on_2_workers_and_resumed_equals_one_process(navsim_root, tmp_path):
    import datasets

    from vega_hf.data.navsim import NavsimReader

    tokens = [s.token for s in NavsimReader(navsim_root, SPLIT)]
    (navsim_root / "tokens.txt").write_text("\n".join(tokens) + "\n")
    single = _build(navsim_root, tmp_path / "single")
    assert list(single) == [f"mini-{i:05d}-of-00003.parquet" for i in range(3)]
    ds = datasets.load_dataset("parquet", data_files=sorted(str(p) for p in (tmp_path / "single" / "data").iterdir()),
                               split="train")
    assert ds["token"] == tokens[:len(ds)] and len(ds) > 0
    assert _build(navsim_root, tmp_path / "ray1", "--ray-address", "auto", "--num-workers", "1") == single
    out = tmp_path / "resumed"
    _build(navsim_root, out)
    lines = (out / "shards.jsonl").read_text().splitlines(keepends=True)
    (out / "shards.jsonl").write_text("".join(lines[:1]))  # only the first shard was recorded
    for name in sorted(single)[1:]:
        (out / "data" / name).unlink()
    assert _build(navsim_root, out, "--ray-address", "auto", "--num-workers", "2") == single
    assert json.loads((out / "manifest.json").read_text())["totals"]["rows"] == len(ds)


# -- evaluate ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def eval_dataset(tmp_path_factory):
    import datasets

    from test_eval_runner import examples as examples_fixture

    rows = []
    for k in range(3):
        for ex in examples_fixture.__wrapped__():
            row = {key: v for key, v in ex.items() if key not in ("history_images", "future_images", "camera")}
            rows.append({**row, "token": f"{row['token']}-{k}-{len(rows)}"})
    path = tmp_path_factory.mktemp("eval") / "ds"
    datasets.Dataset.from_list(rows).save_to_disk(str(path))
    return path


def _evaluate(dataset, out, *extra):
    assert cli(["evaluate", "--dataset", str(dataset), "--baselines", "expert,constant_velocity", "--batch-size",
                "2", "--output", str(out), "--no-progress", *extra]) == 0
    summary = json.loads((out / "summary.json").read_text())
    summary["meta"].pop("seconds")
    assert not (out / "progress.jsonl").exists()
    return (out / "per_example.csv").read_bytes(), summary


def test_evaluate_on_1_and_2_workers_with_a_kill_equals_one_process(eval_dataset, tmp_path, monkeypatch):
    import vega_hf.commands.evaluate_ray as er

    single = _evaluate(eval_dataset, tmp_path / "single")
    assert single[0].count(b"\n") == 1 + 2 * 9
    assert _evaluate(eval_dataset, tmp_path / "ray1", "--ray-address", "auto", "--num-workers", "1") == single
    marker = tmp_path / "ray2.killed"
    monkeypatch.setattr(er, "EvalWorker", KillingEvalWorker)
    assert _evaluate(eval_dataset, tmp_path / "ray2", "--ray-address", "auto", "--num-workers", "2") == single
    assert marker.exists()


def test_evaluate_interrupted_run_resumes(eval_dataset, tmp_path):
    from vega_hf.commands import evaluate as ev
    from vega_hf.eval.runner import evaluate_batch, evaluate_resumable, take

    single = _evaluate(eval_dataset, tmp_path / "single")
    out = tmp_path / "resumed"
    parser = argparse.ArgumentParser()
    ev.add_arguments(parser)
    args = parser.parse_args(["--dataset", str(eval_dataset), "--baselines", "expert,constant_velocity",
                            "--batch-size", "2", "--output", str(out), "--no-progress"])
    args.num_trajectories = 1
    methods, examples = ev.build_methods(args), ev.load_examples(str(eval_dataset), "test")

    def two_then_stop(work):  # the first two batches finish, then the run dies
        for k, (i, a, b) in enumerate(work):
            if k == 2:
                raise KeyboardInterrupt
            yield evaluate_batch(take(examples, a, b), methods, ev._eval_config(args), i)
    with pytest.raises(KeyboardInterrupt):
        evaluate_resumable(examples, methods, ev._eval_config(args), out / "progress.jsonl",
                           ev.fingerprint(args, len(examples)), two_then_stop)
    assert (out / "progress.jsonl").read_text().count("\n") == 3  # header + 2 batches
    assert _evaluate(eval_dataset, out, "--ray-address", "auto", "--num-workers", "2") == single
    with pytest.raises(ValueError, match="other settings"):
        (out / "progress.jsonl").write_text(json.dumps({"fingerprint": {"seed": 5}}) + "\n")
        evaluate_resumable(examples, methods, ev._eval_config(args), out / "progress.jsonl",
                           ev.fingerprint(args, len(examples)))


@pytest.mark.slow  # ~30 s: each actor imports diffusers and loads the embedded pipeline
def test_evaluate_with_the_embedded_pipeline_on_2_actors_equals_one_process(tmp_path):
    """The noise of a batch depends on its index only, so planning on 2 actors gives the same CSV."""
    def run(out, *extra):
        assert cli(["evaluate", "--pipeline", str(TESTS.parent / "src/vega_hf/assets/vega-sim"), "--dataset", "sim",
                    "--sim-config", "tiny", "--max-examples", "4", "--batch-size", "2", "--baselines", "expert",
                    "--output", str(out), "--no-progress", *extra]) == 0
        return (out / "per_example.csv").read_bytes()

    assert run(tmp_path / "ray", "--ray-address", "auto", "--num-workers", "2") == run(tmp_path / "single")
