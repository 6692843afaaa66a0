"""The `vega-hf` dispatcher: the global --threads option and its defaults, one-line errors of a command."""

import os
import sys
import types

import pytest
import torch

from vega_hf.commands import cli
from vega_hf.commands.cli import choose_num_threads


@pytest.mark.parametrize("cpus, load1, expected", [
    (2, 0.0, 2),  # idle box: every core
    (2, 0.4, 2),  # rounding: a little background load costs no thread
    (2, 1.2, 1),  # one other busy process: the one idle core
    (2, 5.0, 1),  # overloaded: never below 1
    (16, 3.6, 12),
    (4, -1.0, 4),  # never above the cores
])
def test_default_is_the_idle_cores(cpus, load1, expected):
    assert choose_num_threads(None, {}, cpus, load1) == expected


def test_environment_and_option_order():
    assert choose_num_threads(None, {"VEGA_HF_NUM_THREADS": "3"}, 2, 2.0) == 3
    assert choose_num_threads(None, {"OMP_NUM_THREADS": "4"}, 2, 0.0) is None  # torch already follows it
    both = {"VEGA_HF_NUM_THREADS": "3", "OMP_NUM_THREADS": "4"}
    assert choose_num_threads(None, both, 2, 0.0) == 3
    assert choose_num_threads(2, both, 16, 0.0) == 2  # the explicit option wins
    with pytest.raises(ValueError, match="VEGA_HF_NUM_THREADS"):
        choose_num_threads(None, {"VEGA_HF_NUM_THREADS": "zero"}, 2, 0.0)


@pytest.fixture
def probe(monkeypatch):
    """A stand-in command ``probe`` that records torch's thread count when it runs, or raises ``--fail``."""
    seen = {}
    module = types.ModuleType("probe_command")
    module.add_arguments = lambda p: p.add_argument("--fail", default=None)

    def main(args):
        if args.fail:
            raise ValueError(args.fail)
        seen["threads"] = torch.get_num_threads()
        return 0

    module.main = main
    monkeypatch.setitem(sys.modules, "probe_command", module)
    monkeypatch.setitem(cli.COMMANDS, "probe", ("probe_command", "test"))
    for name in cli._LIBRARY_BAR_ENVS:  # cli.main sets them; restored (unset) after the test
        monkeypatch.setenv(name, "1")
    before = torch.get_num_threads()
    yield seen
    torch.set_num_threads(before)


def test_threads_option_before_the_command_wins_over_the_environment(probe, monkeypatch):
    monkeypatch.setenv("VEGA_HF_NUM_THREADS", "2")
    assert cli.main(["--threads", "1", "probe"]) == 0 and probe["threads"] == 1
    assert cli.main(["probe"]) == 0 and probe["threads"] == 2


def test_bad_threads_are_usage_errors(probe, monkeypatch, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--threads", "0", "probe"])
    assert exc.value.code == 2 and "--threads" in capsys.readouterr().err
    monkeypatch.setenv("VEGA_HF_NUM_THREADS", "-1")
    with pytest.raises(SystemExit) as exc:
        cli.main(["probe"])
    assert exc.value.code == 2 and "VEGA_HF_NUM_THREADS" in capsys.readouterr().err


def test_a_commands_value_error_is_one_line_and_status_2(probe, capsys):
    assert cli.main(["--threads", "1", "probe", "--fail", "--x: bad\nvalue"]) == 2
    assert capsys.readouterr().err == "vega-hf probe: error: --x: bad value\n"


def test_library_bars_follow_verbose_and_keep_the_users_choice(probe, monkeypatch):
    hub, data = cli._LIBRARY_BAR_ENVS
    monkeypatch.delenv(hub)
    # Imported before cli.main sets the variable: huggingface_hub reads it once, and a "1" read then would stay
    # for the rest of the session.
    from diffusers.utils import logging as diffusers_logging

    monkeypatch.setenv(data, "0")  # the user's own choice: bars on
    try:
        assert cli.main(["probe"]) == 0
        assert os.environ.get(hub) == "1" and os.environ[data] == "0"
        assert cli.main(["--verbose", "probe"]) == 0
        assert hub not in os.environ and os.environ[data] == "0"
        cli.pipeline_loading_bar(False)  # diffusers has no variable: switched in place
        assert not diffusers_logging.is_progress_bar_enabled()
        cli.pipeline_loading_bar(True)
        assert diffusers_logging.is_progress_bar_enabled()
    finally:
        cli.library_progress_bars(True)
