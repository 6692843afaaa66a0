"""Hostile inputs to the training entry points. Each section lists the bad inputs one entry point refuses, with
a ``ValueError`` naming the field or file and what was expected, instead of a raw ``TypeError`` or carrying on:

- the recipe config (:func:`load_train_config`: YAML files and ``section.key=value`` overrides);
- resume (:meth:`TrainingRun.run` from a checkpoint that cannot be read in full).
"""

from __future__ import annotations

import re
import shutil

import pytest
import torch

from vega_hf.training.checkpointing import list_checkpoints
from vega_hf.training.config import load_train_config
from vega_hf.training.loop import TrainingRun

from test_training import tiny_cfg

# ------------------------------------------------------------------------------------------ recipe config

# (override, the field the error must name, what it must say was expected)
WRONG_TYPES = [
    ("optim.lr=[1, 2]", "optim.lr", "a number"),  # a list for a number
    ("optim.lr={a: 1}", "optim.lr", "a number"),  # a mapping for a number
    ("optim.lr.x=1", "optim.lr", "a number"),  # a dotted override one level too deep
    ("optim.lr=.nan", "optim.lr", "a number"),  # YAML's not-a-number passes every `<= 0` check
    ("optim.eps=true", "optim.eps", "a number"),  # a bool for a number
    ("optim.weight_decay=" + "9" * 400, "optim.weight_decay", "a number"),  # an int beyond any float
    ("optim.betas=fast", "optim.betas", "a list of 2 numbers"),  # a string for a list
    ("optim.betas={a: 1}", "optim.betas", "a list of 2 numbers"),  # a mapping for a list
    ("optim.betas=[0.9, fast]", "optim.betas[1]", "a number"),  # a bad element
    ("optim.betas=[0.9]", "optim.betas", "a list of 2 numbers"),
    ("training.max_steps=ten", "training.max_steps", "an integer"),  # a string for an int
    ("training.max_steps=2.5", "training.max_steps", "an integer"),  # a float for an int
    ("training.batch_size=true", "training.batch_size", "an integer"),  # a bool for an int
    ("training.seed=[0]", "training.seed", "an integer"),
    ("training.output_dir=[a, b]", "training.output_dir", "a string"),
    ("training.resume=7", "training.resume", "a string"),  # a number for a string
    ("training.mixed_precision=no", "training.mixed_precision", "a string or null"),  # YAML reads `no` as false
    ("data.max_examples={n: 3}", "data.max_examples", "an integer or null"),
    ("data.precompute_latents=maybe", "data.precompute_latents", "true or false"),  # a string for a bool
    ("data.sim_overrides=[1, 2]", "data.sim_overrides", "a mapping"),  # a list for a dict
    ("data.oversample=stop", "data.oversample", "a mapping"),
    ("model.preset=7", "model.preset", "a string"),
    ("model.config=[world_model]", "model.config", "a mapping"),
    ("model.activation_checkpointing=1", "model.activation_checkpointing", "true or false"),  # an int for a bool
    ("tokenizer.offline_vocab_size=320.0", "tokenizer.offline_vocab_size", "an integer or null"),
    ("vae.random=[1]", "vae.random", "a mapping or null"),
    ("schedule.warmup_steps=[10]", "schedule.warmup_steps", "an integer"),
    ("ema.decay=null", "ema.decay", "a number"),  # null where no null is allowed
    ("ema.update_every=false", "ema.update_every", "an integer"),
    ("lora.experts={act: 1}", "lora.experts", "a list of strings"),  # a dict for a list
    ("lora.modules_to_save=act2embed", "lora.modules_to_save", "a list of strings"),  # not split into letters
    ("lora.modules=[q_proj, 3]", "lora.modules[1]", "a string"),
    ("lora.r=[16]", "lora.r", "an integer"),
    ("export.scheduler_shift=fast", "export.scheduler_shift", "a number"),
    ("export.enabled=yes please", "export.enabled", "true or false"),
]


@pytest.mark.parametrize("override, field, expected", WRONG_TYPES, ids=[w[0][:40] for w in WRONG_TYPES])
def test_config_refuses_a_wrongly_typed_value(override, field, expected):
    with pytest.raises(ValueError, match=rf"^{re.escape(field)} must be {re.escape(expected)}, got "):
        load_train_config(None, [override])


def test_config_names_the_field_of_a_bad_value_in_a_recipe_file(tmp_path):
    (tmp_path / "base.yaml").write_text("training: {max_steps: 3}\n")
    (tmp_path / "bad.yaml").write_text("base: base.yaml\noptim:\n  lr: [1, 2]\n")
    with pytest.raises(ValueError, match=r"^optim\.lr must be a number, got a list \[1, 2\]"):
        load_train_config(tmp_path / "bad.yaml")


@pytest.mark.parametrize("text", ["optim: 0", "optim: false", "optim: ''", "optim: []", "optim: [1, 2]"])
def test_config_refuses_a_section_that_is_not_a_mapping(tmp_path, text):
    (tmp_path / "bad.yaml").write_text(text + "\n")
    with pytest.raises(ValueError, match="config section 'optim' must be a mapping"):
        load_train_config(tmp_path / "bad.yaml")


def test_config_refuses_a_base_that_is_not_a_file_name(tmp_path):
    (tmp_path / "bad.yaml").write_text("base: [a.yaml]\n")
    with pytest.raises(ValueError, match=r"base must be a file name.*got a list"):
        load_train_config(tmp_path / "bad.yaml")


def test_config_refuses_malformed_yaml_naming_the_override_or_file(tmp_path):
    with pytest.raises(ValueError, match=r"override 'optim\.betas=\[0\.9,': the value is not valid YAML"):
        load_train_config(None, ["optim.betas=[0.9,"])
    (tmp_path / "bad.yaml").write_text("optim: {lr: [1, 2}\n")
    with pytest.raises(ValueError, match=r"bad\.yaml' is not valid YAML"):
        load_train_config(tmp_path / "bad.yaml")
    (tmp_path / "bad.yaml").write_bytes(b"optim: {lr: \xff}\n")
    with pytest.raises(ValueError, match=r"bad\.yaml' is not valid YAML"):
        load_train_config(tmp_path / "bad.yaml")


def test_config_lists_unknown_keys_of_mixed_types(tmp_path):
    (tmp_path / "bad.yaml").write_text("optim: {1: 2, speed: 3}\n7: x\n")
    with pytest.raises(ValueError, match=r"unknown config section\(s\) \['7'\]"):
        load_train_config(tmp_path / "bad.yaml")
    (tmp_path / "bad.yaml").write_text("optim: {1: 2, speed: 3}\n")
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['optim.1', 'optim.speed'\]"):
        load_train_config(tmp_path / "bad.yaml")


def test_config_still_reads_what_yaml_leaves_as_text(tmp_path):
    # The conversions the type check must keep: YAML 1.1 reads 1e-3 as a string, quoted numbers are strings,
    # an int is a fine float, lists become tuples, null stays null where allowed, an empty section is {}.
    cfg = load_train_config(None, ["optim.lr=1e-3", "training.max_steps='3'", "optim.max_grad_norm=1",
                                   "optim.betas=[0, 0.99]", "lora.experts=[act]", "data.max_examples=null",
                                   "training.mixed_precision='no'"])
    assert cfg.optim.lr == 1e-3 and cfg.training.max_steps == 3 and cfg.training.mixed_precision == "no"
    assert type(cfg.optim.max_grad_norm) is float and cfg.optim.betas == (0.0, 0.99)
    assert cfg.lora.experts == ("act",) and cfg.data.max_examples is None
    (tmp_path / "empty.yaml").write_text("optim:\ntraining: {seed: 1}\n")
    cfg = load_train_config(tmp_path / "empty.yaml", ["optim.lr=0.5"])
    assert cfg.optim.lr == 0.5 and cfg.training.seed == 1


# ------------------------------------------------------------------------------------------------- resume

@pytest.fixture(scope="module")
def checkpoints(data_path, tmp_path_factory):
    """The checkpoints folder of a finished two-step tiny run (one checkpoint, step 2, with an EMA)."""
    out = tmp_path_factory.mktemp("finished")
    TrainingRun(tiny_cfg(data_path, out, steps=2)).run()
    assert [c.name for c in list_checkpoints(out)] == ["step_00000002"]
    return out / "checkpoints"


def _truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _garbage(path):
    path.write_bytes(bytes((i * 131 + 7) % 256 for i in range(path.stat().st_size)))  # same length, no structure


class _OpensAFile:
    """Unpickling this calls open(<marker>, "w"): a permissive unpickler would create the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


def _foreign_object(path):
    states = _rng_states(path)
    torch.save({**states, "extra": _OpensAFile(path.with_name("unpickled"))}, path)


def _rng_states(path):
    from accelerate.utils import load

    return load(str(path))


def _without_states(path):
    torch.save({"step": 0}, path)  # readable, but holds none of the generator states


def _unusable_torch_state(path):
    # Readable and complete, but torch.set_rng_state refuses a 3-byte state: load_state logs and goes on.
    torch.save({**_rng_states(path), "torch_manual_seed": torch.zeros(3, dtype=torch.uint8)}, path)


def _text(text):
    return lambda path: path.write_text(text)


def _edited(**changes):
    def edit(path):
        import json

        path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))
    return edit


RNG, OPT, SCHED, MODEL, EMA, STATE = ("random_states_0.pkl", "optimizer.bin", "scheduler.bin", "model.safetensors",
                                      "ema.safetensors", "train_state.json")
# (file in the checkpoint, how it is broken, what the error must say after the file's path)
BROKEN_CHECKPOINTS = [
    pytest.param(RNG, _truncate, "cannot be read", id="rng-truncated"),
    pytest.param(RNG, _garbage, "cannot be read", id="rng-garbage"),
    pytest.param(RNG, "missing", "is missing", id="rng-missing"),
    pytest.param(RNG, _foreign_object, "weights-only loader refuses", id="rng-foreign-object"),
    pytest.param(RNG, _without_states, "holds no ['random_state'", id="rng-no-states"),
    pytest.param(RNG, _unusable_torch_state, "['torch_manual_seed'] were not restored", id="rng-not-applied"),
    pytest.param(OPT, _truncate, "cannot be read", id="optimizer-truncated"),
    pytest.param(OPT, _garbage, "cannot be read", id="optimizer-garbage"),
    pytest.param(OPT, "missing", "is missing", id="optimizer-missing"),
    pytest.param(SCHED, _truncate, "cannot be read", id="scheduler-truncated"),
    pytest.param(SCHED, "missing", "is missing", id="scheduler-missing"),
    pytest.param(MODEL, _truncate, "cannot be read", id="model-truncated"),
    pytest.param(MODEL, _garbage, "cannot be read", id="model-garbage"),
    pytest.param(EMA, _truncate, "cannot be read", id="ema-truncated"),
    pytest.param(EMA, "missing", "is missing", id="ema-missing"),
    pytest.param(STATE, _truncate, "cannot be read", id="state-truncated"),
    pytest.param(STATE, _text("[2, 0, 2, 4]"), "expected a JSON object", id="state-a-list"),
    pytest.param(STATE, _text('{"step": 2}'), "expected a JSON object", id="state-missing-keys"),
    pytest.param(STATE, _edited(step="2"), "['step'] must be integers >= 0", id="state-text-step"),
    pytest.param(STATE, _edited(epoch=-1), "['epoch'] must be integers >= 0", id="state-negative-epoch"),
    pytest.param(STATE, _edited(batch_in_epoch=99), "past the end of an epoch of 4 batches", id="state-past-epoch"),
]


@pytest.mark.parametrize("name, breaks, says", BROKEN_CHECKPOINTS)
def test_resume_stops_on_an_unreadable_checkpoint(checkpoints, data_path, tmp_path, name, breaks, says):
    out = tmp_path / "run"
    shutil.copytree(checkpoints, out / "checkpoints")
    target = out / "checkpoints" / "step_00000002" / name
    target.unlink() if breaks == "missing" else breaks(target)
    run = TrainingRun(tiny_cfg(data_path, out, steps=3, extra=["training.resume=auto"]))
    with pytest.raises(ValueError, match=rf"step_00000002.{re.escape(name)}\b.*{re.escape(says)}"):
        run.run()
    # Nothing trained, nothing saved, nothing unpickled beyond plain data; the checkpoint is left as it was for
    # the user to repair or delete.
    assert not (out / "train_log.jsonl").exists() and len(list_checkpoints(out)) == 1
    assert not target.with_name("unpickled").exists()


def test_resume_from_the_intact_checkpoint_still_goes_on(checkpoints, data_path, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(checkpoints, out / "checkpoints")
    result = TrainingRun(tiny_cfg(data_path, out, steps=3, extra=["training.resume=auto"])).run()
    assert result.state.step == 3 and [c.name for c in list_checkpoints(out)][-1] == "step_00000003"


@pytest.mark.slow
def test_two_process_resume_stops_every_process_when_one_rng_file_is_broken(data_path, tmp_path):
    """Each process reads its own random_states_<rank>.pkl: a broken one on rank 1 alone must stop rank 0 as
    well, with an error, rather than leave it waiting forever in the first all-reduce."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from vega_hf.testing_utils import tiny_overrides

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "ACCELERATE_USE_CPU": "1", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(root / "src")}

    def launch(steps):
        overrides = [o for o in tiny_overrides(data_path, str(tmp_path), steps=steps) if not o.startswith("training.resume=")]
        cmd = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
               "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port",
               "29541", str(root / "recipes" / "finetune.py"), "--config",
               str(root / "recipes" / "configs" / "sim_tiny.yaml"), *overrides, "training.batch_size=1",
               "training.checkpoint_every=2", "training.resume=auto"]
        return subprocess.run(cmd, env=env, cwd=root, capture_output=True, text=True, timeout=300,
                              check=False)

    first = launch(2)
    assert first.returncode == 0, first.stderr[-3000:]
    _truncate(tmp_path / "checkpoints" / "step_00000002" / "random_states_1.pkl")
    again = launch(3)  # the timeout turns a hang into a failure
    assert again.returncode != 0
    assert re.search(r"random_states_1\.pkl cannot be read", again.stderr)
    assert "1 other process(es) could not resume" in again.stderr  # rank 0's own error
    assert not (tmp_path / "checkpoints" / "step_00000003").exists()
