"""`vega-hf convert` against hostile and broken inputs: what it refuses, what it cleans up, what it never deletes.

Bad inputs conversion survives, one group each:

  1. deleting data: ``--out`` holding ``--src`` or an input file; ``--overwrite`` on a folder that is not an
     earlier conversion output (user files, a foreign file inside an output, no ``model_index.json``);
  2. killed runs: a conversion SIGKILLed mid-way (its partial folder is removed by the next run), partial
     folders of runs still going or of other outputs (kept), a run killed between its two renames (the
     earlier output is moved back);
  3. permissions: the output gets 0755 / 0644 under umask 022 (and follows another umask), not mkdtemp's 0700;
  4. config vs checkpoint: ``num_hidden_layers: 10**9`` (JSON, ``--set``, SigLIP) or a header numbering a
     layer 999999999 is refused before any model is built, instead of hanging;
  5. ``--set``: a value VegaConfig refuses, a wrong type, an unknown or repeated key -> one-line CLI error
     naming ``--set KEY`` (exit 2); a prompt template without ``{instruction}`` or with an unbalanced ``{``;
  6. errors that name their cause: a truncated / non-safetensors file, an index entry pointing outside
     ``--src``, NaN / infinite tensors (model, VAE, or made by an fp16 cast), invalid JSON.

Release folders come from the synthetic fixtures of tests/test_conversion_fixtures.py.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import stat
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file
from test_conversion import _convert, _no_leftovers, _written
from test_conversion_fixtures import ACT, SMALL_IMAGES, raw, write_release

from vega_hf.commands.cli import main as cli
from vega_hf.conversion.bagel import convert_bagel


@pytest.fixture
def release(tmp_path):
    """A fresh tiny BAGEL release (tests may damage it)."""
    return write_release(tmp_path / "rel")


def _edit_json(path: Path, **changes) -> None:
    data = json.loads(path.read_text())
    data.update(changes)
    path.write_text(json.dumps(data))


def _partials(parent: Path, name: str = "out") -> list[Path]:
    return sorted(p for p in parent.iterdir() if p.name.startswith(f".{name}.partial-"))


def _dead_pid() -> int:
    """The pid of a process that has exited (and been reaped): a fork that exits at once (starting an
    interpreter for it cost ~0.2 s of CPU)."""
    pid = os.fork()
    if pid == 0:
        os._exit(0)
    os.waitpid(pid, 0)
    return pid


def _live_child() -> int:
    """The pid of a fork that sleeps until it is killed (see :func:`_end`)."""
    pid = os.fork()
    if pid == 0:
        time.sleep(120)
        os._exit(0)
    return pid


def _end(pid: int) -> None:
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)


def _error_line(capsys) -> str:
    """The CLI's one-line error (stderr may also hold log lines)."""
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("vega-hf convert: error:")]
    assert len(lines) == 1, lines
    return lines[0]


@contextmanager
def _deadline(seconds: float):
    """Fail the block with TimeoutError instead of hanging the suite (the hole of case 4 was a hang)."""
    def expire(signum, frame):
        raise TimeoutError(f"still running after {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


# ------------------------------------------------------------------------------- 1. deleting user data
def test_out_holding_src_is_refused_and_the_release_survives(tmp_path, capsys):
    """`vega-hf convert vega --src P/release --out P --overwrite` once deleted P and the release in it."""
    src = write_release(tmp_path / "P" / "release", layout="vega")
    before = sorted(p.name for p in src.iterdir())
    rc = cli(["convert", "vega", "--src", str(src), "--out", str(tmp_path / "P"), "--overwrite",
              "--set", "vae_image_max_size=64", "--set", "vit_image_max_size=56"])
    assert rc == 2
    line = _error_line(capsys)
    assert f"--out {tmp_path / 'P'} contains --src" in line and "would delete the release" in line
    assert sorted(p.name for p in src.iterdir()) == before and raw(src)  # still there and readable


@pytest.mark.parametrize("case", ["user_files", "foreign_file_in_output", "no_model_index", "bad_record"])
def test_overwrite_replaces_only_an_earlier_conversion_output(tmp_path, release, case):
    out = tmp_path / "out"
    if case == "user_files":  # e.g. --out pointed at a home or project folder by mistake
        (out / "thesis").mkdir(parents=True)
        (out / "thesis" / "chapter1.tex").write_text("irreplaceable")
    else:
        _convert("bagel", release, out)
        if case == "foreign_file_in_output":
            (out / "model" / "notes.txt").write_text("mine")
        elif case == "no_model_index":
            (out / "model_index.json").unlink()
        else:
            (out / "conversion.json").write_text("{not json")
    files = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    match = {"user_files": "no readable conversion.json", "foreign_file_in_output": r"model/notes\.txt",
             "no_model_index": "no model_index.json", "bad_record": "no readable conversion.json"}[case]
    with pytest.raises(ValueError, match=f"--out {out} is not an earlier conversion output.*{match}"):
        _convert("bagel", release, out, overwrite=True)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == files  # nothing touched
    assert not _partials(tmp_path)


def test_overwrite_of_an_output_that_holds_the_input_is_refused(tmp_path, release):
    """Re-converting from a file inside --out (an absolute --weights) must not replace --out under it."""
    out = tmp_path / "out"
    _convert("bagel", release, out)
    weights = out / "model" / "model.safetensors"
    with pytest.raises(ValueError, match=f"--out {out} contains the input file {weights}"):
        _convert("bagel", release, out, overwrite=True, weights=str(weights))
    assert weights.is_file()


# ----------------------------------------------------------------------------------------- 2. killed runs
def _hanging_conversion(src: Path, out: Path, ready: Path) -> None:
    """Convert ``src`` until the model shards are written, then stop there until killed (runs in a fork)."""
    from vega_hf.conversion import convert

    def hang(*args, **kwargs):
        ready.touch()
        time.sleep(600)

    convert.convert_flux_vae = hang  # only in the forked child: this process keeps the real one
    convert_bagel(src, out, act_sizes=ACT, overrides=SMALL_IMAGES)


def test_a_sigkilled_conversion_leaves_a_partial_folder_that_the_next_run_removes(tmp_path, release, caplog):
    """The conversion runs in a fork of this process (another process, with its own pid, that need not import
    torch again: seconds saved), SIGKILLed as soon as its model shards are written."""
    out, ready = tmp_path / "out", tmp_path / "ready"
    proc = multiprocessing.get_context("fork").Process(target=_hanging_conversion, args=(release, out, ready))
    proc.start()
    try:
        deadline = time.monotonic() + 180
        while not ready.exists() and proc.is_alive() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert ready.exists(), f"the conversion exited with {proc.exitcode}" if not proc.is_alive() else \
            "no progress in 180 s"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.join()
    assert proc.exitcode == -signal.SIGKILL
    (left,) = _partials(tmp_path)  # what a SIGKILL leaves: no handler ran
    assert any(left.glob("model/*.safetensors")) and not out.exists()
    with caplog.at_level("INFO", logger="vega_hf.conversion"):
        _convert("bagel", release, out)
    assert not _partials(tmp_path) and (out / "model_index.json").is_file()
    assert f"removed {left}" in caplog.text and f"process {proc.pid} is gone" in caplog.text


def test_only_partial_folders_of_gone_processes_of_the_same_output_are_removed(tmp_path, release):
    live = _live_child()
    try:
        folders = {name: tmp_path / name for name in (
            f".out.partial-{_dead_pid()}-0badc0de",        # a killed run of `out`: removed
            f".out.partial-{live}-0badc0de",               # a run of `out` still going: kept
            f".out2.partial-{_dead_pid()}-0badc0de",       # another output's leftover: kept
            ".out.partial-k3j2_x9a",                       # no owner recorded (older versions): kept
        )}
        for folder in folders.values():
            (folder / "model").mkdir(parents=True)
        _convert("bagel", release, tmp_path / "out")
        kept = {name for name, folder in folders.items() if folder.exists()}
        assert kept == set(list(folders)[1:])
    finally:
        _end(live)


def test_a_run_killed_between_its_two_renames_gets_the_earlier_output_back(tmp_path, release, caplog):
    out = tmp_path / "out"
    _convert("bagel", release, out)
    old = tmp_path / f".out.old-{_dead_pid()}-0badc0de"
    old.mkdir()
    os.replace(out, old / "out")  # --overwrite moved the earlier output aside, then was SIGKILLed
    with caplog.at_level("WARNING", logger="vega_hf.conversion"), pytest.raises(ValueError, match="already exists"):
        _convert("bagel", release, out)  # the earlier output is back, and is not replaced without --overwrite
    assert (out / "conversion.json").is_file() and not old.exists() and f"restored {out}" in caplog.text


# ------------------------------------------------------------------------------------------ 3. permissions
@pytest.mark.parametrize("umask, folder_mode, file_mode", [(0o022, 0o755, 0o644), (0o027, 0o750, 0o640)])
def test_output_gets_ordinary_permissions_from_the_umask(tmp_path, release, umask, folder_mode, file_mode):
    previous = os.umask(umask)
    try:
        _convert("bagel", release, tmp_path / "out")
    finally:
        os.umask(previous)
    paths = [tmp_path / "out", *(tmp_path / "out").rglob("*")]
    modes = {p.relative_to(tmp_path).as_posix(): stat.S_IMODE(p.stat().st_mode) for p in paths}
    wrong = {p: oct(m) for p, m in modes.items()
             if m != (folder_mode if (tmp_path / p).is_dir() else file_mode)}
    assert not wrong and len(modes) > 10, wrong


# ------------------------------------------------------------------------------ 4. config vs checkpoint
@pytest.mark.parametrize("case, match", [
    ("llm_json", "llm_config.json num_hidden_layers is 1000000000 but the weights have 2 language-model layers"),
    ("set", "--set num_hidden_layers is 1000000000 but the weights have 2"),
    ("vit_json", "vit_config.json num_hidden_layers .*would run 999999999 SigLIP layers but the weights have 2"),
    ("hostile_header", "number their language-model layers up to 999999999 but lack layers"),
])
def test_a_huge_layer_count_is_refused_before_any_model_is_built(tmp_path, case, match):
    extra = {"language_model.model.layers.999999999.mlp.gate_proj.weight": torch.zeros(1)} \
        if case == "hostile_header" else None
    src = write_release(tmp_path / "rel", extra=extra)
    overrides = dict(SMALL_IMAGES)
    if case in ("llm_json", "hostile_header"):
        _edit_json(src / "llm_config.json", num_hidden_layers=10**9)
    elif case == "vit_json":
        _edit_json(src / "vit_config.json", num_hidden_layers=10**9)
    else:
        overrides["num_hidden_layers"] = 10**9
    with _deadline(20), pytest.raises(ValueError, match=match):  # before the fix: TimeoutError (a hang)
        convert_bagel(src, tmp_path / "out", act_sizes=ACT, overrides=overrides)
    _no_leftovers(tmp_path)


# ------------------------------------------------------------------------------------------- 5. --set
def _cli_convert(src: Path, out: Path, *sets: str) -> int:
    args = ["convert", "bagel", "--src", str(src), "--out", str(out), "--act-hidden-size", "16",
            "--act-intermediate-size", "32"]
    for item in ("vae_image_max_size=64", "vit_image_max_size=56", *sets):
        args += ["--set", item]
    return cli(args)


@pytest.mark.parametrize("item, match", [
    ("action_horizon=0", "--set action_horizon: VegaConfig.action_horizon must be a positive integer"),
    ("image_timestep_shift=big", "--set image_timestep_shift: expected a number like the default 1.0, got 'big'"),
    ("no_such_field=1", "--set no_such_field: 'no_such_field' is not a VegaConfig field"),
    ("vit_image_max_size=28", "--set vit_image_max_size is given twice (56 and 28)"),
])
def test_a_bad_set_is_a_one_line_error_naming_set_and_the_key(tmp_path, release, capsys, item, match):
    assert _cli_convert(release, tmp_path / "out", item) == 2
    assert match in _error_line(capsys)
    _no_leftovers(tmp_path)


# DEPENDS ON VegaConfig validating prompt_template (another engineer's change to configuration_vega.py): until
# VegaConfig refuses these templates the conversion accepts them and this test fails. Not weakened on purpose.
@pytest.mark.parametrize("template", ["Drive carefully.", "Instruction: {instruction"])
def test_a_prompt_template_that_would_drop_the_instruction_is_refused(tmp_path, release, capsys, template):
    assert _cli_convert(release, tmp_path / "out", f"prompt_template={template}") == 2
    assert "--set prompt_template: " in _error_line(capsys)
    _no_leftovers(tmp_path)


# ---------------------------------------------------------------------------- 6. errors that name the cause
@pytest.mark.parametrize("name, damage", [("ema.safetensors", "truncate"), ("ae.safetensors", "text")])
def test_a_broken_safetensors_file_is_named(tmp_path, release, name, damage):
    path = release / name
    if damage == "truncate":  # an interrupted download
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    else:
        path.write_text("<html>404 Not Found</html>")
    with pytest.raises(ValueError, match=f"{path} is not a complete safetensors file"):
        _convert("bagel", release, tmp_path / "out")
    _no_leftovers(tmp_path)


@pytest.mark.parametrize("where", ["parent", "absolute"])
def test_an_index_entry_pointing_outside_src_is_refused(tmp_path, where):
    src = write_release(tmp_path / "rel", weights_name="full.safetensors")
    sd = raw(src, "full.safetensors")
    (src / "full.safetensors").unlink()
    keys = sorted(sd)
    outside = tmp_path / "elsewhere" / "part.safetensors"  # a real shard: without the check it is read
    outside.parent.mkdir()
    save_file({k: sd[k] for k in keys[1::2]}, str(outside))
    save_file({k: sd[k] for k in keys[::2]}, str(src / "model-00001-of-00002.safetensors"))
    entry = "../elsewhere/part.safetensors" if where == "parent" else str(outside)
    weight_map = {k: "model-00001-of-00002.safetensors" for k in keys[::2]} | {k: entry for k in keys[1::2]}
    (src / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    with pytest.raises(ValueError, match=f"weight_map entry '{keys[1]}' -> '{entry}' is not a file inside"):
        _convert("bagel", src, tmp_path / "out")
    _no_leftovers(tmp_path)


@pytest.mark.parametrize("where", ["model", "vae"])
def test_nan_tensors_are_refused_by_name_unless_allowed(tmp_path, where, caplog):
    bad = torch.randn(32, 16)
    bad[3, 4] = float("nan")
    bad[5, 6] = float("inf")
    src = write_release(tmp_path / "rel", extra={"connector.fc1.weight": bad} if where == "model" else None)
    name, file = ("connector.fc1.weight", "ema.safetensors") if where == "model" else \
        ("decoder.conv_in.bias", "ae.safetensors")
    if where == "vae":
        vae = raw(src, "ae.safetensors")
        vae[name][0] = float("nan")
        save_file(vae, str(src / "ae.safetensors"))
    with pytest.raises(ValueError, match=f"tensor '{name}' of {file} has {2 if where == 'model' else 1} NaN"):
        _convert("bagel", src, tmp_path / "out")
    _no_leftovers(tmp_path)
    with caplog.at_level("WARNING", logger="vega_hf.conversion"):
        _convert("bagel", src, tmp_path / "out", allow_non_finite=True)
    assert f"tensor '{name}' of {file}" in caplog.text and "converted anyway" in caplog.text
    if where == "model":
        assert torch.isnan(_written(tmp_path / "out" / "model")["connector.fc1.weight"]).sum() == 1


def test_a_cast_that_overflows_to_inf_is_refused(tmp_path):
    big = torch.randn(32, 16)
    big[0, 0] = 1e6  # fine in fp32, inf in fp16 (max 65504)
    src = write_release(tmp_path / "rel", extra={"connector.fc1.weight": big})
    with pytest.raises(ValueError, match="'connector.fc1.weight' of ema.safetensors has 1 NaN / infinite values "
                                         r"\(of 512\) after the cast to torch.float16"):
        _convert("bagel", src, tmp_path / "out", dtype="fp16")
    _no_leftovers(tmp_path)


@pytest.mark.parametrize("name, match", [("llm_config.json", "llm_config.json is not valid JSON"),
                                         ("tokenizer.json", "rel: its tokenizer files cannot be loaded")])
def test_invalid_json_is_named(tmp_path, release, name, match):
    (release / name).write_text('{"hidden_size": 32,')
    with pytest.raises(ValueError, match=match):
        _convert("bagel", release, tmp_path / "out")
