"""Recipes: every YAML runs two steps on the tiny model; a 2-process CPU run matches the single-process run;
the accelerate launcher configs are valid."""

from __future__ import annotations

import importlib.util
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from vega_hf.training.config import load_train_config, read_yaml
from vega_hf.training.loop import TrainingRun
from vega_hf.testing_utils import tiny_overrides

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "recipes" / "configs").glob("*.yaml"))
LAUNCHERS = sorted((ROOT / "recipes" / "accelerate").glob("*.yaml"))


def _log(path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines()]


def test_the_expected_configs_exist():
    names = {p.stem for p in CONFIGS}
    want = {"sim_tiny", "vega_7b_navsim", "lora", "ablation_no_world_model", "ablation_next_frame",
            "ablation_random_frame", "ablation_planner_und", "ablation_planner_gen", "ablation_interleave_2",
            "ablation_interleave_4", "ablation_interleave_6", "sim_vega", "sim_vega_no_world_model"}
    assert want <= names, want - names
    assert {"cpu", "single_gpu", "multi_gpu_ddp", "fsdp_8gpu", "deepspeed_zero3"} <= {p.stem for p in LAUNCHERS}


@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_every_config_runs_two_steps_on_the_tiny_model(path, data_path, tmp_path):
    raw = read_yaml(path)
    lora = bool((raw.get("lora") or {}).get("enabled"))
    extra = ["export.enabled=true"] if lora else []  # the LoRA export (adapter + merged pipeline) is checked below
    cfg = load_train_config(path, tiny_overrides(data_path, str(tmp_path), (raw.get("model") or {}).get("config"))
                            + extra)
    trainer = TrainingRun(cfg)
    switches = (raw.get("model") or {}).get("config") or {}
    for key in ("world_model", "planner_expert", "history_actions", "interleave_length"):
        if key in switches:
            assert getattr(trainer.config, key) == switches[key]  # the ablation switch reached the model
    result = trainer.run()
    assert result.state.step == 2
    log = _log(tmp_path / "train_log.jsonl")
    assert [r["step"] for r in log] == [1, 2] and all(r["loss"] == r["loss"] for r in log)
    assert (trainer.config.world_model == "none") == all(r["image_loss"] != r["image_loss"] for r in log)
    if lora:
        from peft import PeftModel

        from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline

        assert 0 < trainer.param_counts["trainable"] < trainer.param_counts["total"] / 2
        pipe = VegaPipeline.from_pretrained(result.export_dir)  # merged EMA weights
        from vega_hf.training.components import build_model

        base = build_model(cfg)  # the frozen base: the same seeded initialisation
        adapter = PeftModel.from_pretrained(base, str(Path(result.export_dir) / "lora_adapter"))
        # The saved adapter holds the EMA of the adapter weights; merged, it gives the exported model.
        merged = dict(adapter.merge_and_unload().named_parameters())
        for name, p in pipe.model.named_parameters():
            torch.testing.assert_close(p, merged[name], atol=1e-6, rtol=1e-5)


def _free_port() -> int:
    """A port no other test (or xdist worker) holds now: the rendezvous of a two-process run listens on it."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _two_process_overrides(data_path) -> list[str]:
    """The tiny 3-step run both sides share; each side adds its output folder and per-process batch."""
    common = tiny_overrides(data_path, "", steps=3)
    return [o for o in common if not o.startswith("training.output_dir")] + [
        "training.gradient_accumulation_steps=1", "optim.lr=1e-2", "schedule.warmup_steps=0"]


@pytest.fixture(scope="module")
def single_process_log(data_path, tmp_path_factory):
    """One process with the global batch of 2 (2 samples in 2 forward passes): the reference of the two-process
    runs below."""
    out = tmp_path_factory.mktemp("single")
    single = load_train_config(None, _two_process_overrides(data_path) + [
        f"training.output_dir={out}", "training.batch_size=2", "training.gradient_accumulation_steps=2"])
    TrainingRun(single).run()
    return _log(out / "train_log.jsonl")


def _assert_matches_single_process(one: list[dict], two: list[dict]) -> None:
    assert [r["step"] for r in two] == [1, 2, 3] and all(r["samples"] == 2 * r["step"] for r in two)
    for a, b in zip(one, two):
        for key in ("loss", "action_loss", "image_loss", "grad_norm"):
            assert b[key] == pytest.approx(a[key], rel=1e-4, abs=1e-6), (key, a, b)
    assert one[0]["loss"] != one[2]["loss"]  # the curve moves, so agreement after step 1 means something


def _finetune_rank(argv: list[str], report_dir: str) -> None:
    """One rank of the forked two-process run: the recipe's own ``main`` on its command line, then a note of the
    process group it trained in (read back by the test: a forked worker's return value is not)."""
    import torch.distributed as dist
    from accelerate import PartialState

    assert _load_recipe("finetune").main(argv) == 0
    state = PartialState()
    Path(report_dir, f"rank{dist.get_rank()}.json").write_text(json.dumps({
        "pid": os.getpid(), "backend": dist.get_backend(), "world_size": dist.get_world_size(),
        "process_index": state.process_index, "distributed_type": state.distributed_type.name}))


def _load_recipe(name: str):
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_two_process_cpu_run_matches_single_process(data_path, tmp_path, monkeypatch, single_process_log):
    """Same global batch of 2: one process with 2 samples vs 2 DDP processes (gloo, CPU) with 1 each, each rank
    running recipes/finetune.py's ``main`` with the recipe's config. The ranks are forked from this process by
    accelerate's ``notebook_launcher`` (torch elastic, as ``accelerate launch`` uses) instead of two fresh
    interpreters that import the whole stack again (measured under load: 13 s of CPU instead of 38 s); the slow
    test_accelerate_launch_cli_run_matches_single_process keeps the ``accelerate launch`` command line itself."""
    import signal

    from accelerate import notebook_launcher
    from accelerate.state import AcceleratorState, GradientState

    def reset_accelerate():
        AcceleratorState._reset_state(reset_partial_state=True)
        GradientState._reset_state()

    # Earlier tests of this worker built an Accelerator: its state (one process) would be inherited by the forked
    # ranks, and notebook_launcher refuses to start while it exists. Each rank starts as a fresh interpreter would.
    reset_accelerate()
    monkeypatch.setenv("ACCELERATE_USE_CPU", "1")  # as the CLI test's environment: DDP over gloo on the CPU
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    argv = ["--config", str(ROOT / "recipes" / "configs" / "sim_tiny.yaml"), *_two_process_overrides(data_path),
            f"training.output_dir={tmp_path / 'multi'}", "training.batch_size=1"]
    report = tmp_path / "ranks"
    report.mkdir()
    # torch elastic installs its own SIGINT/SIGTERM/... handlers in this process and names them in an environment
    # variable: later tests keep pytest's handlers and environment (monkeypatch restores the variable).
    monkeypatch.delenv("TORCHELASTIC_SIGNALS_TO_HANDLE", raising=False)
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)}
    try:
        notebook_launcher(_finetune_rank, (argv, str(report)), num_processes=2, use_port=str(_free_port()))
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
        reset_accelerate()
    ranks = [json.loads((report / f"rank{i}.json").read_text()) for i in range(2)]
    assert [r["process_index"] for r in ranks] == [0, 1]
    assert all(r["backend"] == "gloo" and r["world_size"] == 2 and r["distributed_type"] == "MULTI_CPU"
               for r in ranks)
    assert len({r["pid"] for r in ranks} | {os.getpid()}) == 3  # two forked processes, not this one
    _assert_matches_single_process(single_process_log, _log(tmp_path / "multi" / "train_log.jsonl"))


@pytest.mark.slow
def test_accelerate_launch_cli_run_matches_single_process(data_path, tmp_path, single_process_log):
    """The same two-process run through the ``accelerate launch`` command line (fresh interpreters); the forked
    test_two_process_cpu_run_matches_single_process makes the same checks in a third of the time."""
    env = {**os.environ, "ACCELERATE_USE_CPU": "1", "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false",
           "PYTHONPATH": str(ROOT / "src")}
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
           "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no",
           "--main_process_port", str(_free_port()),
           str(ROOT / "recipes" / "finetune.py"), "--config", str(ROOT / "recipes" / "configs" / "sim_tiny.yaml"),
           *_two_process_overrides(data_path), f"training.output_dir={tmp_path / 'multi'}", "training.batch_size=1"]
    proc = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    _assert_matches_single_process(single_process_log, _log(tmp_path / "multi" / "train_log.jsonl"))


@pytest.mark.parametrize("path", LAUNCHERS, ids=[p.stem for p in LAUNCHERS])
def test_accelerate_configs_are_valid(path):
    from accelerate.commands.config.config_args import load_config_from_file
    from accelerate.commands.launch import launch_command_parser

    cfg = load_config_from_file(str(path))  # refuses unknown top-level keys
    data = yaml.safe_load(path.read_text())
    flags = {a.dest for a in launch_command_parser()._actions}
    for section in ("fsdp_config", "deepspeed_config"):
        unknown = set(data.get(section) or {}) - flags
        assert not unknown, f"{path.name}: {section} keys accelerate launch does not know: {unknown}"
    if path.stem == "fsdp_8gpu":
        f = cfg.fsdp_config
        assert cfg.num_processes == 8 and cfg.mixed_precision == "bf16"
        assert f["fsdp_reshard_after_forward"] == "HYBRID_SHARD" and f["fsdp_activation_checkpointing"] is True
        assert f["fsdp_transformer_layer_cls_to_wrap"].split(",")[0] == "VegaDecoderLayer"
        # accelerate resolves the wrap class by name among the model's modules: it must find the decoder layer.
        from accelerate.utils.dataclasses import get_module_class_from_name
        from helpers import tiny_model

        model = tiny_model()
        assert get_module_class_from_name(model, "VegaDecoderLayer") is type(model.layers[0])
    if path.stem == "deepspeed_zero3":
        assert cfg.deepspeed_config["zero_stage"] == 3


@pytest.mark.slow
def test_sigkill_and_restart_equals_uninterrupted_run(data_path, tmp_path):
    """A real kill -9 of the training process after a checkpoint, then the same command again (the in-process
    test_kill_and_resume_equals_uninterrupted_run covers the same logic in a fraction of the time)."""
    import signal
    import time

    from safetensors.torch import load_file

    def command(out):
        overrides = tiny_overrides(data_path, str(out), steps=12)
        overrides = [o for o in overrides if not o.startswith(("training.checkpoint_every", "training.resume"))]
        return [sys.executable, str(ROOT / "recipes" / "finetune.py"), "--config",
                str(ROOT / "recipes" / "configs" / "sim_tiny.yaml"), *overrides, "training.checkpoint_every=4",
                "training.resume=auto"]

    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT / "src")}
    subprocess.run(command(tmp_path / "full"), env=env, cwd=ROOT, check=True, capture_output=True, timeout=600)
    proc = subprocess.Popen(command(tmp_path / "killed"), env=env, cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    marker = tmp_path / "killed" / "checkpoints" / "step_00000004" / "train_state.json"
    deadline = time.time() + 300
    while not marker.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert marker.exists()
    subprocess.run(command(tmp_path / "killed"), env=env, cwd=ROOT, check=True, capture_output=True, timeout=600)
    a = load_file(tmp_path / "full" / "checkpoints" / "step_00000012" / "model.safetensors")
    b = load_file(tmp_path / "killed" / "checkpoints" / "step_00000012" / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_tune_sampling_scores_the_validation_seeds_as_evaluate_does(tmp_path, monkeypatch):
    import datasets
    import importlib.util

    from vega_hf.eval.baselines import PipelinePlanner
    from vega_hf.eval.runner import EvalConfig, Method, evaluate
    from vega_hf.commands.plan import random_tiny_pipeline
    from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline

    spec = importlib.util.spec_from_file_location("tune_sampling", ROOT / "recipes" / "tune_sampling.py")
    tune = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tune)
    # The script gives each job os.cpu_count() // --jobs torch threads: one core here, so that this process keeps
    # the one thread of tests/conftest.py (two threads spin-wait for each other on a busy 2-core machine).
    monkeypatch.setattr(tune.os, "cpu_count", lambda: 1)
    # A folder with planning defaults of its own: the grid points must still be read over the paper's settings.
    tiny = random_tiny_pipeline()
    VegaPipeline(**tiny.components, sampling={"num_trajectories": 2, "select": "medoid", "text_guidance_scale": 2.0,
                                              "num_inference_steps": 2}).save_pretrained(tmp_path / "pipe")
    grid = [{"num_inference_steps": 3}, {"num_inference_steps": 3, "num_trajectories": 3, "select": "medoid"}]
    (tmp_path / "grid.json").write_text(json.dumps(grid))
    assert tune.main(["--pipeline", str(tmp_path / "pipe"), "--out", str(tmp_path / "out"), "--sim-config", "tiny",
                      "--scenes", "1", "--grid", str(tmp_path / "grid.json")]) == 0
    out = json.loads((tmp_path / "out" / "results.json").read_text())
    val = datasets.load_from_disk(str(tmp_path / "out" / "validation"))
    assert {s.split("-")[1] for s in val["scene_id"]} == {str(tune.VALIDATION_SEED_START)}  # not a train/test seed
    pipe = VegaPipeline.from_pretrained(tmp_path / "pipe")
    pipe.set_progress_bar_config(disable=True)
    for settings, got in zip(grid, out["results"]):
        kw = {"text_guidance_scale": 4.0, "select": lambda scene, plans: 0, **settings}  # the paper's, plan 0
        n = kw.pop("num_trajectories", 1)
        direct = evaluate(val, [Method("vega", PipelinePlanner(pipe, seed=0, **kw), "given", n, "x")],
                          EvalConfig(progress=False)).summary["vega"]
        assert got["settings"] == settings
        assert got["followed"] == direct["instruction"]["followed"] and got["pdms"] == direct["pdm"]["pdms"]
