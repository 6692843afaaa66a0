"""The README's commands are quiet: no warnings, no library bars, no escape codes in a log, one bar per job; and
without ``--ray-address`` they never import Ray (nor gradio, which only ``vega-hf serve`` needs).

Each command runs as ``python -m vega_hf ARGS`` does, in a fresh interpreter: stderr goes to a log file (not a
terminal: no progress bar may be drawn there, since tqdm's carriage-return redraws fill a log file) or to a
pseudo-terminal (where the job's own bar, and only it, is drawn). ``--verbose`` brings the libraries' bars back.
To pay the imports (seconds) once, one interpreter runs the quiet commands one after another, as a user runs
them in turn: ``sim build`` and ``evaluate`` in a log, ``evaluate`` on the terminal, ``annotate rule-based``
in a log. What a library prints only once per process (import-time output; with ``PYTHONWARNINGS=default`` each
warning once per place) therefore lands in an earlier run's log, and every log is checked. After the last command
the same interpreter checks that the model's Auto classes registered when the model was imported (the evaluate
runs imported it through the pipeline folder): no second interpreter importing torch and transformers for that.
``--verbose`` and the light import probe are in tests/test_cli_startup.py.
Inputs are tiny: a 1 + 1 scene InstructScene-Sim build, 1 example of its test split with one plan, a NAVSIM log
of 16 frames.
"""

from __future__ import annotations

import argparse
import fcntl
import inspect
import json
import os
import pty
import re
import select
import struct
import subprocess
import sys
import termios
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EMBEDDED = ROOT / "src" / "vega_hf" / "assets" / "vega-sim"
# Bars the libraries draw; each is off unless --verbose.
LIBRARY_BARS = ("Loading pipeline components", "Loading weights", "Generating train split", "Generating test split",
                "Saving the dataset", "it/s]", "s/it]")
ESCAPES = re.compile(r"\x1b\[|\r")  # ANSI sequences (tqdm's cursor-up for nested bars) and bar redraws
# A tqdm bar with a total, as "evaluate:  50%|": group 1 is its description ('' for a bar without one).
BAR_DESC = re.compile(r"(?:^|[\r\n])([^\r\n|]*?):?\s+\d+%\|")
TTY = "tty"  # a run's stderr: the pseudo-terminal (else the name of its log file)

def run_cli(argv: list[str], out, err, rebind: bool = False) -> int:
    """``python -m vega_hf ARGV`` in this interpreter (runpy runs vega_hf/__main__.py as -m does), its exit
    status returned; fds 1 and 2 are pointed at ``out`` and ``err`` (a file name, or an open fd such as a
    pseudo-terminal's). sys.stdout / sys.stderr write through those fds (isatty() asks the fd each time); with
    ``rebind`` they are replaced by new streams on them first (a test process, whose pytest replaced them).
    Its source also runs in DRIVER's fresh interpreters, so it imports what it needs itself."""
    import os
    import runpy
    import sys

    for fd, target in ((1, out), (2, err)):
        new = target if isinstance(target, int) else os.open(target, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        os.dup2(new, fd)
        if new != target:
            os.close(new)
    if rebind:
        sys.stdout = open(1, "w", closefd=False, buffering=1)  # noqa: SIM115 - the streams until the process exits
        sys.stderr = open(2, "w", closefd=False, buffering=1)  # noqa: SIM115
    sys.argv, code = ["vega-hf", *argv], 0
    try:
        runpy.run_module("vega_hf", run_name="__main__")
    except SystemExit as exc:
        code = exc.code
    sys.stdout.flush()
    sys.stderr.flush()
    return code


# Each (argv, stdout file, stderr file or fd) of the runs through run_cli in turn, in one fresh interpreter; the
# first run that fails stops the rest. After each run, the modules of NEVER_IMPORTED loaded so far are appended
# to the report file (one JSON list a line).
# ``before`` / ``after``: Python source run in the interpreter before the first run and after the last one
# (the Auto classes stage rides on the quiet interpreter that way).
DRIVER = inspect.getsource(run_cli) + textwrap.dedent("""
    import json, sys

    runs, report, never, before, after = json.loads(sys.argv[1])
    exec(before, {"__name__": "before"})
    for argv, out, err in runs:
        code = run_cli(argv, out, err)
        with open(report, "a") as file:
            print(json.dumps([name for name in never if name in sys.modules]), file=file)
        if code:
            sys.exit(code)
    exec(after, {"__name__": "after"})
""")
NEVER_IMPORTED = ("ray", "gradio")

# Run after the last command (DRIVER's ``after``): writes "auto ok" or its error to the file named by RESULTS.
AUTO_STAGE = textwrap.dedent("""
    try:
        from transformers import AutoConfig, AutoModel
        from vega_hf import VegaConfig, VegaModel
        assert AutoConfig.for_model("vega").__class__ is VegaConfig
        assert AutoModel.from_config(VegaConfig.tiny()).__class__ is VegaModel
        line = "auto ok"
    except Exception as exc:
        line = "auto " + repr(exc)
    with open({results!r}, "w") as file:
        print(line, file=file)
""")


def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HF_HUB_DISABLE", "HF_DATASETS_DISABLE"))}
    # PYTHONWARNINGS=default: every warning once per place, DeprecationWarnings of library code included, which
    # Python hides by default; stricter than a user's run, so nothing can hide behind the default filters.
    env.update(VEGA_HF_NUM_THREADS="1", HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", PYTHONWARNINGS="default")
    env.pop("TQDM_DISABLE", None)
    return env


def _drain(master: int, proc: subprocess.Popen) -> bytes:
    """What the command writes to the terminal, read while it runs (a full pty buffer would block it)."""
    chunks = []
    while True:
        ready, _, _ = select.select([master], [], [], 1.0)
        if ready:
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO: the command closed its end
                break
            if not data:
                break
            chunks.append(data)
        elif proc.poll() is not None:
            break
    return b"".join(chunks)


def vega_hf(runs: list[tuple[list[str], bool]], cwd: Path, tag: str, before: str = "",
            after: str = "") -> list[tuple[str, str, list[str]]]:
    """(stdout, stderr, the NEVER_IMPORTED modules loaded by then) of each ``python -m vega_hf ARGV`` of ``runs``
    ((argv, stderr on the terminal?) pairs), run in turn in one fresh interpreter, with the Python source
    ``before`` run first and ``after`` last; its files are named ``tag*`` in ``cwd``. Output is read as bytes:
    text mode would turn tqdm's carriage returns into newlines."""
    master, slave = pty.openpty()
    # A terminal of 120 x 40: tqdm draws nothing on one of width 0 (a fresh pty's size).
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    spec = [(argv, str(cwd / f"{tag}{i}.out"), slave if tty else str(cwd / f"{tag}{i}.log"))
            for i, (argv, tty) in enumerate(runs)]
    report = cwd / f"{tag}.imported.jsonl"
    with open(cwd / f"{tag}.err", "wb") as start:  # what fails before the first run points fd 2 elsewhere
        proc = subprocess.Popen([sys.executable, "-c", DRIVER, json.dumps([spec, str(report), NEVER_IMPORTED, before, after])],
                                cwd=cwd, env=_env(), stderr=start, pass_fds=(slave,))
    os.close(slave)
    terminal = _drain(master, proc).decode(errors="replace")
    proc.wait(timeout=300)
    os.close(master)
    imported = [json.loads(line) for line in report.read_text().splitlines()] if report.exists() else []
    results = []
    for (_, out, err), loaded in zip(spec, imported):
        text = terminal if isinstance(err, int) else Path(err).read_bytes().decode(errors="replace")
        results.append((Path(out).read_text(), text, loaded))
    assert proc.returncode == 0 and len(results) == len(runs), ((cwd / f"{tag}.err").read_text()[-3000:],
                                                                [e[-3000:] for _, e, _ in results])
    return results


def assert_quiet(stderr: str) -> None:
    """No warning, no library bar and (stderr being a log) no bar or escape code at all."""
    warnings = [line for line in stderr.splitlines() if re.search(r"warn", line, re.IGNORECASE)]
    assert not warnings, warnings
    assert not [bar for bar in LIBRARY_BARS if bar in stderr], stderr[-2000:]
    assert not ESCAPES.search(stderr), repr(stderr[-2000:])
    assert not BAR_DESC.search(stderr), stderr[-2000:]  # nor a bar of our own: stderr is not a terminal here


def bar_names(stderr: str) -> set[str]:
    """The descriptions of the tqdm bars drawn on a terminal ('' for a bar without one)."""
    return {m.strip() for m in BAR_DESC.findall(stderr)}


def _evaluate(work: Path, output: str) -> list[str]:
    """``vega-hf evaluate`` argv: the embedded model on 1 test example, one plan (one example is enough for the
    bar: tqdm draws it at 0/1 and again at 1/1, and a per-batch bar would be drawn inside it in between)."""
    return ["evaluate", "--pipeline", str(EMBEDDED), "--dataset", str(work / "sim"), "--split", "test",
            "--max-examples", "1", "--batch-size", "1", "--num-trajectories", "1", "--baselines", "constant_velocity",
            "--output", output]


@pytest.fixture(scope="module")
def quiet_runs(tmp_path_factory) -> tuple[Path, dict[str, tuple[str, str, list[str]]]]:
    """(folder, name -> (stdout, stderr, NEVER_IMPORTED modules loaded by then)) of, in one interpreter: ``sim
    build --config tiny`` on 1 + 1 scenes, ``evaluate`` of its test split in a log, then on the terminal, and
    ``annotate rule-based`` of a 16-frame NAVSIM log; then the Auto classes stage (its line in auto.txt)."""
    from test_navsim_reader import SPLIT, build_log

    work = tmp_path_factory.mktemp("quiet")
    build_log(work / "navsim", "log_a", n=16, seed=1)
    build = ["sim", "build", "--config", "tiny", "--num-train", "1", "--num-test", "1", "--out", "sim",
             "--cache-dir", "cache"]
    annotate = ["annotate", "rule-based", "--navsim-root", str(work / "navsim"), "--split", SPLIT, "--out",
                "rule.jsonl"]
    runs = {"build": (build, False), "log": (_evaluate(work, "eval_log"), False),
            "tty": (_evaluate(work, "eval_tty"), True), "annotate": (annotate, False)}
    after = AUTO_STAGE.format(results=str(work / "auto.txt"))
    return work, dict(zip(runs, vega_hf(list(runs.values()), cwd=work, tag="quiet", after=after)))


def test_sim_build_is_quiet(quiet_runs):
    out, err, _ = quiet_runs[1]["build"]
    assert re.search(r"saved train: [1-9]\d* rows, test: [1-9]\d* rows", out), (out, err[-2000:])
    assert_quiet(err)


def test_evaluate_in_a_log_is_quiet(quiet_runs):
    out, err, _ = quiet_runs[1]["log"]
    assert "wrote" in out and "vega" in out
    assert_quiet(err)


def test_evaluate_on_a_terminal_draws_one_bar_in_examples(quiet_runs):
    out, err, _ = quiet_runs[1]["tty"]
    assert "wrote" in out
    assert bar_names(err) == {"evaluate"}, repr(err[-2000:])  # no per-batch denoising bar inside it
    assert "example/s" in err or "s/example" in err  # counted in examples
    assert "\x1b[A" not in err  # tqdm moves the cursor up only to redraw a nested bar
    assert not [bar for bar in LIBRARY_BARS if bar in err]
    assert not re.search("warn", err, re.IGNORECASE)


def test_annotate_rule_based_in_a_log_is_quiet(quiet_runs):
    work, runs = quiet_runs
    assert_quiet(runs["annotate"][1])
    assert len((work / "rule.jsonl").read_text().splitlines()) > 0


def test_commands_without_ray_address_never_import_ray(quiet_runs):
    """Nor gradio (only ``vega-hf serve`` needs it): checked after each command of the quiet interpreter."""
    loaded = {name: modules for name, (_, _, modules) in quiet_runs[1].items()}
    assert loaded == {name: [] for name in quiet_runs[1]}


def test_import_is_lazy_and_auto_classes_register_when_the_model_is_imported(quiet_runs):
    # Lazy: tests/test_cli_startup.py checks that `import vega_hf` loads neither torch nor transformers; here,
    # in an interpreter that imported the model only through the commands, the Auto classes know it.
    assert (quiet_runs[0] / "auto.txt").read_text().strip() == "auto ok"


def test_plan_random_tiny_is_quiet(tmp_path, capsys):
    """In-process (a subprocess would spend most of this test importing): the per-step bar is drawn whatever
    stderr is, so capturing it here shows it as well as a pipe would."""
    from vega_hf.commands import cli

    assert cli.main(["--threads", "1", "plan", "--random-tiny", "--output", str(tmp_path / "plan.json")]) == 0
    captured = capsys.readouterr()
    assert "trajectory 0" in captured.out
    assert_quiet(captured.err)


def _options_without_help(parser: argparse.ArgumentParser, path: str) -> list[str]:
    missing = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                missing += _options_without_help(sub, f"{path} {name}")
        elif not isinstance(action, argparse._HelpAction) and not action.help:
            missing.append(f"{path} {'/'.join(action.option_strings) or action.dest}")
    return missing


@pytest.mark.parametrize("command", ["evaluate", "demo", "sim", "annotate", "serve", "plan", "convert", "instructscene"])
def test_every_option_has_a_description(command):
    from vega_hf.commands import cli

    parser = cli.build_parser(command)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    missing = _options_without_help(sub, command)
    assert not missing
    assert all(a.help for a in parser._actions if not isinstance(a, argparse._SubParsersAction))  # --threads, ...
