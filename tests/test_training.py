"""Training pieces: recipe config, frame windows and targets, EMA, LoRA, exact resume, export."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from vega_hf.utils import poses as P
from vega_hf.models.vega.configuration_vega import VegaConfig
from vega_hf.training.checkpointing import list_checkpoints
from vega_hf.training.ema import EMA
from vega_hf.training.lora import apply_lora, count_parameters, lora_target_regex
from vega_hf.training.config import SECTIONS, LoraSection, TrainConfig, apply_overrides, load_train_config
from vega_hf.training.data import EpochSampler, example_targets, frame_window
from vega_hf.training.loop import TrainingRun
from vega_hf.testing_utils import synthetic_rows, synthetic_trajectory, tiny_overrides

from helpers import tiny_model, tiny_tokenizer, training_batch


def tiny_cfg(data_path, out, steps=2, extra=()):
    return load_train_config(None, tiny_overrides(data_path, str(out), steps=steps) + list(extra))


# ------------------------------------------------------------------------------------------------ config

def test_config_defaults_are_the_paper_run():
    cfg = load_train_config()
    assert (cfg.optim.lr, cfg.optim.betas, cfg.optim.eps, cfg.optim.weight_decay, cfg.optim.max_grad_norm) == (
        2e-5, (0.9, 0.95), 1e-15, 0.0, 1.0)
    assert (cfg.schedule.name, cfg.schedule.warmup_steps, cfg.ema.decay) == ("constant_with_warmup", 2500, 0.9999)


def test_config_base_overrides_and_errors(tmp_path):
    cfg = load_train_config("recipes/configs/ablation_no_world_model.yaml", ["optim.betas=[0.9, 0.99]"])
    assert cfg.model.config["world_model"] == "none" and cfg.training.max_steps == 200000  # from the base
    assert cfg.optim.betas == (0.9, 0.99)
    assert apply_overrides({}, ["model.config.world_model=none"]) == {"model": {"config": {"world_model": "none"}}}
    with pytest.raises(ValueError, match=r"training\.max_step"):
        load_train_config(None, ["training.max_step=3"])
    with pytest.raises(ValueError, match="multiple of"):
        load_train_config(None, ["training.batch_size=3", "training.gradient_accumulation_steps=2"])
    with pytest.raises(ValueError, match="lora.experts"):
        load_train_config(None, ["lora.experts=[vit]"])
    with pytest.raises(ValueError, match="section.key=value"):
        apply_overrides({}, ["max_steps=3"])
    loop = tmp_path / "a.yaml"
    loop.write_text("base: a.yaml\n")
    with pytest.raises(ValueError, match="loops"):
        load_train_config(str(loop))


# (override, the error it must raise): what draccus refuses (reworded to name the field), what it would
# convert quietly (refused by check_kind before decoding) and what only validate() sees (NaN).
CONFIG_ERRORS = [
    ("training.max_steps=ten", r"^training\.max_steps must be an integer, got the string 'ten'$"),  # draccus
    ("optim.betas=[0.9]", r"^optim\.betas must be a list of 2 numbers, got a list \[0\.9\]$"),  # draccus: length
    ("optim.betas=[0.9, fast]", r"^optim\.betas\[1\] must be a number, got the string 'fast'$"),  # draccus: item
    ("training.max_steps=true", r"^training\.max_steps must be an integer, got a boolean true$"),  # draccus: 1
    ("optim.lr=[1, 2]", r"^optim\.lr must be a number, got a list \[1, 2\]$"),
    ("training.output_dir=null", r"^training\.output_dir must be a string, got null$"),  # draccus: None
    ("training.resume=7", r"^training\.resume must be a string, got an integer 7$"),  # draccus: '7'
    ("export.name=yes", r"^export\.name must be a string, got a boolean true \(YAML reads yes"),  # draccus: 'True'
    ("lora.modules_to_save=act2embed", r"^lora\.modules_to_save must be a list of strings, got the string"),
    ("model.config=[[world_model, none]]", r"^model\.config must be a mapping, got a list"),  # draccus: a dict
    ("optim.lr=.nan", r"^optim\.lr must be a number, got nan$"),  # validate(): NaN passes `lr <= 0`
    ("export.scheduler_shift=.nan", r"^export\.scheduler_shift must be a number, got nan$"),
    ("training.max_step=3", r"^unknown key\(s\) \['training\.max_step'\]; training takes \["),
    ("export.sampling={steps: 3}", r"^export\.sampling: unknown keys \['steps'\]"),  # __post_init__ via draccus
]


@pytest.mark.parametrize("override, message", CONFIG_ERRORS, ids=[e[0] for e in CONFIG_ERRORS])
def test_config_errors_name_the_field_and_what_it_takes(override, message):
    with pytest.raises(ValueError, match=message):
        load_train_config(None, [override])


def test_config_decodes_yaml_values_through_draccus():
    cfg = load_train_config(None, ["optim.lr=1e-3", "optim.betas=[0, 0.99]", "lora.modules_to_save=[act2embed]",
                                   "training.mixed_precision=null", "model.pretrained=null", "data.max_examples=5",
                                   "model.config={world_model: none, layers: {n: 2}}", "vae.random=null",
                                   "data.sim_overrides={num_train_scenes: 3}"])
    assert cfg.optim.lr == 0.001 and cfg.optim.betas == (0.0, 0.99) and type(cfg.optim.betas[0]) is float
    assert cfg.lora.modules_to_save == ("act2embed",) and cfg.lora.experts == ("act", "gen")
    assert cfg.training.mixed_precision is None and cfg.model.pretrained is None and cfg.data.max_examples == 5
    assert cfg.model.config == {"world_model": "none", "layers": {"n": 2}} and cfg.vae.random is None
    assert cfg.data.sim_overrides == {"num_train_scenes": 3}
    assert TrainConfig.from_dict({"optim": {"lr": "1e-3"}}, source="x.yaml").source == "x.yaml"


def _finetune_recipe():
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("finetune_recipe",
                                                  Path(__file__).parents[1] / "recipes" / "finetune.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    return recipe


def test_finetune_help_lists_every_config_field_with_its_help_and_default():
    recipe = _finetune_recipe()
    text = " ".join(recipe.build_parser()[0].format_help().split())  # unwrapped
    assert "--training.max_steps int optimiser steps to train for (default: 200000)" in text
    assert "--optim.betas LIST AdamW betas" in text and "--config YAML" in text
    for name, section in SECTIONS.items():
        for f in dataclasses.fields(section):
            assert f"--{name}.{f.name} " in text
    args = recipe.parse_args(["--config", "a.yaml", "optim.lr=1e-4", "--training.max_steps", "5", "--lora",
                              "--optim.betas", "[0.9, 0.99]", "ema.enabled=false"])
    assert args.overrides == ["training.max_steps=5", "optim.betas=[0.9, 0.99]", "optim.lr=1e-4",
                              "ema.enabled=false"]
    assert args.config == "a.yaml" and args.lora and not hasattr(args, "training.max_steps")


def test_unset_environment_variable_is_refused(monkeypatch):
    monkeypatch.delenv("VEGA_INIT", raising=False)
    cfg = load_train_config("recipes/configs/vega_7b_navsim.yaml")
    assert cfg.model.pretrained == "${VEGA_INIT}"
    from vega_hf.training.components import build_model

    with pytest.raises(ValueError, match="model.pretrained.*not set"):
        build_model(cfg)


# --------------------------------------------------------------------------------------- windows / targets

@pytest.mark.parametrize("kw, frames, current, targets", [
    ({}, (0, 1, 2, 3), 3, (11,)),
    ({"world_model": "next_frame"}, (0, 1, 2, 3), 3, (4,)),
    ({"world_model": "none"}, (0, 1, 2, 3), 3, ()),
    ({"world_model": "random_frame"}, (0, 1, 2, 3), 3, tuple(range(4, 12))),
    ({"history_actions": "interleave", "interleave_length": 2}, (2, 3), 3, (11,)),
    ({"history_actions": "interleave", "interleave_length": 6}, (0, 1, 2, 3, 4, 5), 5, (11,)),
    ({"history_actions": "interleave", "interleave_length": 6, "world_model": "random_frame"}, tuple(range(6)), 5,
     tuple(range(6, 12))),
])
def test_frame_window(kw, frames, current, targets):
    w = frame_window(VegaConfig.tiny(**kw))
    assert (w.frames, w.current, w.targets) == (frames, current, targets)


def test_frame_window_refuses_too_long_history():
    with pytest.raises(ValueError, match="no room"):
        frame_window(VegaConfig.tiny(history_actions="interleave", interleave_length=7))


def test_example_targets_match_hand_computed_deltas():
    cfg = VegaConfig.tiny()
    poses = synthetic_trajectory(4.0, 0.0)  # straight at 4 m/s: every step is (2 m, 0, 0)
    out = example_targets({"poses": poses}, cfg, frame_window(cfg))
    want = (torch.tensor([2.0, 0.0, 0.0]) - torch.tensor(cfg.action_mean)) / torch.tensor(cfg.action_std)
    torch.testing.assert_close(out["target_actions"], want.expand(8, 3))
    assert out["past_actions"] is None
    # Interleave 6: the sample's "now" is frame 5; poses are re-expressed in its frame.
    cfg6 = VegaConfig.tiny(history_actions="interleave", interleave_length=6)
    poses = synthetic_trajectory(6.0, 0.1)
    out6 = example_targets({"poses": poses}, cfg6, frame_window(cfg6))
    local = P.global_to_local(poses, poses[5])
    want_plan = torch.as_tensor(P.poses_to_deltas(local[6:14]), dtype=torch.float32)
    torch.testing.assert_close(out6["target_actions"] * torch.tensor(cfg6.action_std) + torch.tensor(cfg6.action_mean),
                               want_plan, atol=1e-5, rtol=0)
    assert out6["past_actions"].shape == (5, 3)
    # Constant-velocity prior: the target is the offset from the last past delta (frame 4 -> 5), so a
    # trajectory that keeps its speed and yaw rate has all-zero targets and a speed change does not.
    cfg_cv = VegaConfig.tiny(history_actions="interleave", interleave_length=6, action_prior="constant_velocity")
    cv = example_targets({"poses": poses}, cfg_cv, frame_window(cfg_cv))
    torch.testing.assert_close(cv["target_actions"], torch.zeros(8, 3), atol=1e-6, rtol=0)
    torch.testing.assert_close(cv["past_actions"], out6["past_actions"])
    braking = poses.copy()
    braking[6:] = braking[5]  # stops dead after "now"
    cv_stop = example_targets({"poses": braking}, cfg_cv, frame_window(cfg_cv))["target_actions"]
    last = torch.as_tensor(P.poses_to_deltas(local[5:6], start=local[4]), dtype=torch.float32)
    torch.testing.assert_close(cv_stop, (-last / torch.tensor(cfg_cv.action_std)).expand(8, 3), atol=1e-5, rtol=0)


# ---------------------------------------------------------------------------------------------------- EMA

def test_ema_matches_hand_computed_average(tmp_path):
    p = torch.nn.Parameter(torch.tensor([1.0, 2.0]))
    frozen = torch.nn.Parameter(torch.tensor([5.0]), requires_grad=False)
    ema = EMA([("p", p), ("frozen", frozen)], decay=0.9)
    assert list(ema.shadow) == ["p"]
    with torch.no_grad():
        p.copy_(torch.tensor([3.0, 4.0]))
    ema.step([("p", p)], 1)
    torch.testing.assert_close(ema.shadow["p"], torch.tensor([0.9 * 1 + 0.1 * 3, 0.9 * 2 + 0.1 * 4]))
    ema.save(tmp_path / "ema.safetensors")
    other = EMA([("p", p)], decay=0.9)
    other.load(tmp_path / "ema.safetensors")
    assert torch.equal(other.shadow["p"], ema.shadow["p"]) and other.num_updates == 1
    with ema.swapped_into([("p", p)]):
        torch.testing.assert_close(p.detach(), ema.shadow["p"])
    assert torch.equal(p.detach(), torch.tensor([3.0, 4.0]))


# --------------------------------------------------------------------------------------------------- LoRA

def _lora_expected(model, experts, modules, r):
    n = 0
    for name, mod in model.named_modules():
        parts = name.split(".")
        if len(parts) >= 5 and parts[2] == "experts" and parts[3] in experts and parts[-1] in modules:
            n += r * (mod.in_features + mod.out_features)
    return n


def test_lora_trains_only_targeted_experts_and_round_trips(tmp_path):
    from peft import PeftModel

    from vega_hf.models.vega.modeling_vega import VegaModel

    tok = tiny_tokenizer()
    base = tiny_model(seed=1)
    base.save_pretrained(tmp_path / "base")
    lora = LoraSection(enabled=True, r=2, alpha=4, experts=("act",), modules=("q_proj", "v_proj", "down_proj"))
    assert lora_target_regex(("act",), ("q_proj", "down_proj")) == r"(.*\.)?layers\.\d+\.experts\.(act)\.(q_proj|mlp\.down_proj)"
    model = apply_lora(VegaModel.from_pretrained(tmp_path / "base", attn_implementation="eager"), lora)
    counts = count_parameters(model)
    assert counts["trainable"] == _lora_expected(base, ("act",), ("q_proj", "v_proj", "down_proj"), 2) > 0
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert all(".experts.act." in n and "lora_" in n for n in trainable)
    # One optimiser step: the adapters move, nothing else does.
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    packed = training_batch(model.config, tok, 2, seed=0)
    model.train()
    model(packed, generator=torch.Generator().manual_seed(0)).loss.backward()
    opt.step()
    changed = {n for n, p in model.named_parameters() if not torch.equal(p.detach(), before[n])}
    assert changed and changed <= trainable
    # Adapter save -> PeftModel.from_pretrained -> merge: the same predictions all along.
    model.eval()
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    with torch.no_grad():
        ref = model(packed, generator=g()).action_prediction
    model.save_pretrained(tmp_path / "adapter")
    assert (tmp_path / "adapter" / "adapter_model.safetensors").is_file()
    reloaded = PeftModel.from_pretrained(VegaModel.from_pretrained(tmp_path / "base", attn_implementation="eager"),
                                         tmp_path / "adapter").eval()
    merged = reloaded.merge_and_unload()
    with torch.no_grad():
        torch.testing.assert_close(reloaded(packed, generator=g()).action_prediction, ref)
        torch.testing.assert_close(merged(packed, generator=g()).action_prediction, ref, atol=1e-5, rtol=1e-5)
    assert isinstance(merged, VegaModel) and not any("lora" in n for n, _ in merged.named_parameters())


# ------------------------------------------------------------------------------------------------- resume

def _weights(trainer):
    sd = trainer.acc.unwrap_model(trainer.model).state_dict()
    return {k: v.detach().clone() for k, v in sd.items()}


def test_kill_and_resume_equals_uninterrupted_run(data_path, tmp_path):
    # 8 rows, batch 2 -> 4 steps per epoch; 8 steps = 2 epochs; a checkpoint every 2 steps. The run is killed
    # after steps 3, 5 and 7, so each restart throws a step away and resumes mid-epoch 0, at the epoch
    # boundary and mid-epoch 1 (a skipping loader in a later epoch).
    extra = ["training.checkpoint_every=2", "training.gradient_accumulation_steps=2", "ema.decay=0.5"]
    full = TrainingRun(tiny_cfg(data_path, tmp_path / "full", steps=8, extra=extra))
    full.run()
    part_cfg = tiny_cfg(data_path, tmp_path / "part", steps=8, extra=extra + ["training.keep_checkpoints=1"])
    for kill_at in (3, 5, 7):
        assert TrainingRun(part_cfg).run(should_stop=lambda s, k=kill_at: s.step == k).stopped_early
        assert [c.name for c in list_checkpoints(tmp_path / "part")] == [f"step_{kill_at - 1:08d}"]
        part_cfg.training.resume = "auto"
    resumed = TrainingRun(part_cfg)
    initial = _weights(resumed)  # the seeded initialisation: what a resume that restored nothing would train from
    result = resumed.run()
    assert result.state.step == 8 and result.state.epoch == 1
    a, b = _weights(full), _weights(resumed)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert all(torch.equal(full.ema.shadow[k], resumed.ema.shadow[k]) for k in full.ema.shadow)
    # ... and the losses logged after the last resume point are the uninterrupted run's.
    log_full = [json.loads(x) for x in (tmp_path / "full" / "train_log.jsonl").read_text().splitlines()]
    log_part = [json.loads(x) for x in (tmp_path / "part" / "train_log.jsonl").read_text().splitlines()]
    assert [r["loss"] for r in log_full[6:]] == [r["loss"] for r in log_part[-2:]]
    # Each restart trained from its checkpoint on (a run that restored nothing would start again at step 1).
    assert [r["step"] for r in log_part] == [1, 2, 3, 3, 4, 5, 5, 6, 7, 7, 8]
    # Other weights really differ (the comparison can fail): the initial ones (no run of its own needed).
    assert not all(torch.equal(a[k], initial[k]) for k in a)


def test_oversampling_repeats_rows_of_a_speed_label_every_epoch(data_path, tmp_path):
    import datasets

    rows = datasets.load_from_disk(data_path)
    speeds = [r["speed"] for r in rows["labels"]]
    label = max(set(speeds), key=speeds.count)
    trainer = TrainingRun(tiny_cfg(data_path, tmp_path / "run", steps=1, extra=[f"data.oversample={{{label}: 3}}"]))
    sampler = trainer.sampler
    want = [3 if s == label else 1 for s in speeds]
    for epoch in (0, 1):
        sampler.set_epoch(epoch)
        order = list(sampler)
        assert len(order) == len(sampler) == sum(want)
        assert [order.count(i) for i in range(len(rows))] == want
    sampler.set_epoch(0)
    first = list(sampler)
    sampler.set_epoch(1)
    assert first != list(sampler)  # a fresh permutation per epoch
    assert len(list(EpochSampler(len(rows), 0))) == len(rows)  # no oversampling: each row once
    with pytest.raises(ValueError, match="repeats"):
        EpochSampler(3, 0, [1, 0, 1])
    with pytest.raises(ValueError, match="data.oversample: keys"):
        load_train_config(None, ["data.oversample={parked: 2}"])
    with pytest.raises(ValueError, match="data.oversample.stop"):
        load_train_config(None, ["data.oversample={stop: 1.5}"])


# ------------------------------------------------------------------------------------------------- export

def test_export_writes_an_ema_pipeline_with_card(data_path, tmp_path):
    from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline

    cfg = tiny_cfg(data_path, tmp_path / "run", steps=2, extra=["export.enabled=true", "ema.decay=0.5",
                                                                 f"export.model_card={tmp_path / 'card.md'}",
                                                                 "export.sampling={num_trajectories: 2, select: medoid}"])
    trainer = TrainingRun(cfg)
    result = trainer.run()
    pipe = VegaPipeline.from_pretrained(result.export_dir)
    exported = dict(pipe.model.named_parameters())
    for name, shadow in trainer.ema.shadow.items():
        assert torch.equal(exported[name].detach(), shadow), name
    live = dict(trainer.acc.unwrap_model(trainer.model).named_parameters())
    assert any(not torch.equal(live[n].detach(), s) for n, s in trainer.ema.shadow.items())  # EMA != live weights
    info = json.loads((tmp_path / "run" / "pipeline" / "run_info.json").read_text())
    assert info["training"]["steps"] == 2 and info["data"]["examples"] == 8
    card = (tmp_path / "card.md").read_text()
    assert "2 optimiser steps" in card and "Not evaluated yet" in card
    assert "history actions `none`, action prior `mean`." in card and info["model"]["action_dx_knee"] is None
    assert info["sampling"]["num_trajectories"] == 2 and info["sampling"]["text_guidance_scale"] == 4.0
    assert "Planning defaults of the folder: `num_trajectories` 2, `select` medoid (the rest as in the paper)." in card
    rows = synthetic_rows(1, seed=5)
    out = pipe(images=list(rows[0]["history_images"]), instruction="Turn left.", num_inference_steps=3,
               generator=torch.Generator().manual_seed(0))
    assert np.asarray(out.trajectories).shape == (1, 2, 8, 3)  # the exported folder plans 2 per scene


def test_model_card_includes_evaluation_tables(tmp_path):
    from vega_hf.eval.baselines import expert_planner
    from vega_hf.eval.runner import EvalConfig, Method, evaluate
    from vega_hf.eval.tables import summary_to_json
    from vega_hf.training.cards import write_model_card

    result = evaluate(synthetic_rows(2), [Method("expert", expert_planner, description="ground truth")],
                      EvalConfig(progress=False))
    (tmp_path / "summary.json").write_text(summary_to_json(result.summary, {"split": "test"}))
    cfg = load_train_config("recipes/configs/sim_vega.yaml")
    info = {"name": "vega-test", "recipe": "x.yaml", "config": cfg.to_dict(), "notes": "",
            "model": {"parameters": {"total": 10, "trainable": 10}, "experts": ["und"], "widths": {"und": 8},
                      "layers": 1, "planner_expert": "act", "world_model": "plan_end", "history_actions": "none",
                      "vae_image": 128, "vit_image": 112, "vocab_size": 300},
            "data": {"source": "disk", "split": "train", "sim_config": "default", "path": "d", "examples": 2},
            "training": {"steps": 3, "epochs": 1.0, "samples_seen": 6, "global_batch": 2, "seconds": 5.0,
                         "final_log": {}, "mean_last_10": {"loss": 0.5}},
            "hardware": {"device": "CPU", "num_processes": 1, "distributed_type": "NO", "mixed_precision": "no"}}
    (tmp_path / "run_info.json").write_text(json.dumps(info))
    out = write_model_card(tmp_path / "run_info.json", tmp_path / "card.md", {"sim test": tmp_path / "summary.json"})
    card = out.read_text()
    assert "### sim test" in card and "| expert |" in card and "loss 0.5000" in card and "lr 0.001" in card
    # A run_info without the action-space fields takes them from the recipe (sim_vega.yaml's choices).
    assert "action prior `constant_velocity`, dx companded below 2.0 m." in card
    assert "`text_guidance_scale` 2.0, `num_trajectories` 9, `select` medoid (the rest as in the paper)" in card
