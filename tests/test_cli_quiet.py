"""The README's commands are quiet: no warnings, no library bars, no escape codes in a log, one bar per job.

Each command runs as a subprocess, as a user runs it: stderr captured through a pipe (not a terminal: no
progress bar may be drawn there, since tqdm's carriage-return redraws fill a log file) or through a
pseudo-terminal (where the job's own bar, and only it, is drawn). ``--verbose`` brings the libraries' bars back.
Inputs are tiny: a 2 + 1 scene InstructScene-Sim build, 2 examples of its test split with one plan each.
"""

from __future__ import annotations

import argparse
import fcntl
import os
import pty
import re
import select
import struct
import subprocess
import sys
import termios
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


def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HF_HUB_DISABLE", "HF_DATASETS_DISABLE"))}
    # PYTHONWARNINGS=default: every warning once per place, DeprecationWarnings of library code included, which
    # Python hides by default; stricter than a user's run, so nothing can hide behind the default filters.
    env.update(VEGA_HF_NUM_THREADS="1", HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", PYTHONWARNINGS="default")
    env.pop("TQDM_DISABLE", None)
    return env


def vega_hf(*args: str, cwd: Path, tty: bool = False) -> tuple[str, str]:
    """(stdout, stderr) of ``python -m vega_hf ARGS``; stderr is a pipe, or a pseudo-terminal with ``tty``."""
    cmd = [sys.executable, "-m", "vega_hf", *args]
    if not tty:
        # Bytes, decoded here: text=True would turn tqdm's carriage returns into newlines.
        proc = subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, timeout=300, check=False)
        out, err = proc.stdout.decode(), proc.stderr.decode(errors="replace")
        assert proc.returncode == 0, err[-3000:]
        return out, err
    master, slave = pty.openpty()
    # A terminal of 120 x 40: tqdm draws nothing on one of width 0 (a fresh pty's size).
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    proc = subprocess.Popen(cmd, cwd=cwd, env=_env(), stdout=subprocess.PIPE, stderr=slave)
    os.close(slave)
    chunks = []
    while True:  # drain the terminal while the command runs (a full pty buffer would block it)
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
    out = proc.stdout.read().decode()
    proc.wait(timeout=300)
    os.close(master)
    err = b"".join(chunks).decode(errors="replace")
    assert proc.returncode == 0, err[-3000:]
    return out, err


def assert_quiet(stderr: str) -> None:
    """No warning, no library bar and (stderr being a pipe) no bar or escape code at all."""
    warnings = [line for line in stderr.splitlines() if re.search(r"warn", line, re.IGNORECASE)]
    assert not warnings, warnings
    assert not [bar for bar in LIBRARY_BARS if bar in stderr], stderr[-2000:]
    assert not ESCAPES.search(stderr), repr(stderr[-2000:])
    assert not BAR_DESC.search(stderr), stderr[-2000:]  # nor a bar of our own: stderr is not a terminal here


def bar_names(stderr: str) -> set[str]:
    """The descriptions of the tqdm bars drawn on a terminal ('' for a bar without one)."""
    return {m.strip() for m in BAR_DESC.findall(stderr)}


@pytest.fixture(scope="module")
def sim_split(tmp_path_factory) -> tuple[Path, str]:
    """``vega-hf sim build --config tiny`` on 2 + 1 scenes (its stderr is checked as well)."""
    work = tmp_path_factory.mktemp("quiet")
    _, err = vega_hf("sim", "build", "--config", "tiny", "--num-train", "2", "--num-test", "1", "--out", "sim",
                     "--cache-dir", "cache", cwd=work)
    return work, err


def _evaluate(work: Path, tty: bool = False, verbose: bool = False) -> tuple[str, str]:
    """``vega-hf evaluate`` of the embedded model on 2 test examples (one plan each, one batch per example;
    one example with ``verbose``)."""
    prefix = ("--verbose",) if verbose else ()
    return vega_hf(*prefix, "evaluate", "--pipeline", str(EMBEDDED), "--dataset", str(work / "sim"), "--split",
                   "test", "--max-examples", "1" if verbose else "2", "--batch-size", "1", "--num-trajectories",
                   "1", "--baselines", "constant_velocity", "--output", f"eval_{int(tty)}{int(verbose)}", cwd=work,
                   tty=tty)


def test_sim_build_is_quiet(sim_split):
    _, err = sim_split
    assert_quiet(err)


def test_evaluate_in_a_log_is_quiet(sim_split):
    work, _ = sim_split
    out, err = _evaluate(work)
    assert "wrote" in out and "vega" in out
    assert_quiet(err)


def test_evaluate_on_a_terminal_draws_one_bar_in_examples(sim_split):
    work, _ = sim_split
    _, err = _evaluate(work, tty=True)
    assert bar_names(err) == {"evaluate"}, repr(err[-2000:])  # no per-batch denoising bar inside it
    assert "example/s" in err or "s/example" in err  # counted in examples
    assert "\x1b[A" not in err  # tqdm moves the cursor up only to redraw a nested bar
    assert not [bar for bar in LIBRARY_BARS if bar in err]


def test_verbose_brings_the_library_bars_back(sim_split):
    work, _ = sim_split
    _, err = _evaluate(work, verbose=True)
    assert "Loading pipeline components" in err and "Loading weights" in err
    assert "it/s]" in err or "s/it]" in err  # the per-step denoising bar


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
