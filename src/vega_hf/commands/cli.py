"""The ``vega-hf`` command line.

Each sub-command lives in the module that owns its job; this file only dispatches. A sub-command module
exposes ``add_arguments(parser)`` and ``main(args) -> int``; it is imported only when its command runs, so
``vega-hf --help`` stays fast and one broken optional dependency cannot break the other commands.

Global options come before the command: ``vega-hf --threads 1 demo`` (or ``VEGA_HF_NUM_THREADS=1 vega-hf demo``;
the default is in :func:`choose_num_threads`) and ``--verbose``. Without ``--verbose`` the libraries' own
progress bars (diffusers' "Loading pipeline components", transformers' "Loading weights", datasets' "Generating
... split", the pipeline's per-step denoising bar) are off, so a long job shows one bar of its own, counted in
the user's units (examples, scenes, steps), and only on a terminal (see :func:`library_progress_bars`).
A ``ValueError`` raised by a command (a bad argument, an input the model cannot take) is reported as one line,
``vega-hf COMMAND: error: ...``, with exit status 2, like argparse's own usage errors; any other exception
keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Mapping

# command -> (module, help). Commands with their own sub-commands (sim, annotate, instructscene, convert) define them in
# their module's add_arguments.
COMMANDS = {
    "demo": ("vega_hf.commands.demo", "plan held-out sim scenes for several instructions with the embedded model"),
    "plan": ("vega_hf.commands.plan", "plan one scene from image files and an instruction"),
    "sim": ("vega_hf.commands.sim", "InstructScene-Sim: preview scenes, build or export data"),
    "evaluate": ("vega_hf.commands.evaluate", "plan and score a dataset split (PDMS / EPDMS, instruction following)"),
    "annotate": ("vega_hf.commands.annotate", "annotate NAVSIM scenes with instructions (rule-based or VLM)"),
    "instructscene": ("vega_hf.commands.instructscene", "build InstructScene (NAVSIM scenes + instructions) as "
                      "Parquet shards, resumable, optionally on Ray"),
    "serve": ("vega_hf.commands.serve", "a Gradio web demo: plan sim scenes or uploaded frames, compare instructions"),
    "convert": ("vega_hf.commands.convert", "convert BAGEL-7B-MoT or Vega release checkpoints"),
}

# Commands that load a VegaPipeline: diffusers' loading bar is switched for them (each also sets its pipeline's
# per-step bar from ``args.verbose``).
PIPELINE_COMMANDS = ("demo", "plan", "evaluate", "serve")
THREADS_ENV = "VEGA_HF_NUM_THREADS"
# Global options that take a value: the word after them is not the command.
_GLOBAL_VALUE_OPTIONS = ("--threads",)
# Read by huggingface_hub (and transformers through it) and datasets when they are imported: set before any
# command imports them, they switch those libraries' bars off in this process and in the processes it starts.
_LIBRARY_BAR_ENVS = ("HF_HUB_DISABLE_PROGRESS_BARS", "HF_DATASETS_DISABLE_PROGRESS_BARS")
# Libraries switched in place when already imported: (module, function suffix, the module holding the value of
# the environment variable it read at import, that name). huggingface_hub and datasets let that value win over
# their functions (and warn), so they are switched only when it was unset.
_LIBRARY_BAR_SWITCHES = (
    ("huggingface_hub.utils", "progress_bars", "huggingface_hub.constants", "HF_HUB_DISABLE_PROGRESS_BARS"),
    ("datasets", "progress_bars", "datasets.config", "HF_DATASETS_DISABLE_PROGRESS_BARS"),
    ("transformers.utils.logging", "progress_bar", None, None),
    ("diffusers.utils.logging", "progress_bar", None, None))


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return value


def choose_num_threads(option: int | None, env: Mapping[str, str], cpus: int, load1: float) -> int | None:
    """The torch intra-op thread count for a command, or None to leave torch's own choice.

    torch starts one OpenMP thread per core and its threads spin-wait for each other at every op, so on a
    shared machine whose cores are busy with other work each op waits for a descheduled thread: the demo took
    102 s with the default threads and 19 s with one thread (same output) on a 2-core box with one other busy
    process. Hence, in order: ``--threads`` (``option``); the ``VEGA_HF_NUM_THREADS`` environment variable;
    None when ``OMP_NUM_THREADS`` is set (the user already chose; torch reads it); else the idle cores,
    ``max(1, min(cpus, cpus - round(load1)))``.

    Args:
        option: the ``--threads`` value, or None.
        env: the environment (``os.environ``).
        cpus: the cores this process may run on (``len(os.sched_getaffinity(0))``).
        load1: the 1-minute load average (``os.getloadavg()[0]``).
    Raises:
        ValueError: ``VEGA_HF_NUM_THREADS`` is not a whole number >= 1.
    """
    if option is not None:
        return option
    text = env.get(THREADS_ENV, "").strip()
    if text:
        try:
            return _positive_int(text)
        except argparse.ArgumentTypeError as err:
            raise ValueError(f"{THREADS_ENV}: {err}") from None
    if env.get("OMP_NUM_THREADS", "").strip():
        return None
    return max(1, min(cpus, cpus - round(load1)))


def _cpus_and_load() -> tuple[int, float]:
    """(usable cores, 1-minute load average) of this machine; the load is 0 where the OS does not report it."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows: no affinity API
        cpus = os.cpu_count() or 1
    try:
        load1 = os.getloadavg()[0]
    except (AttributeError, OSError):  # Windows
        load1 = 0.0
    return cpus, load1


def _apply_num_threads(option: int | None) -> None:
    """Set torch's thread count for a command that runs (imports torch, so never for ``--help``)."""
    cpus, load1 = _cpus_and_load()
    threads = choose_num_threads(option, os.environ, cpus, load1)
    if threads is not None:
        import torch

        torch.set_num_threads(threads)


def library_progress_bars(enabled: bool) -> None:
    """Switch the libraries' own progress bars on (``--verbose``) or off (the default) for this process.

    huggingface_hub, transformers and datasets read an environment variable when they are imported, and the CLI
    sets it before any command imports them (a value the user set is kept, except that ``--verbose`` removes a
    "1"). Libraries already imported (in-process callers, tests) are switched through their own functions;
    diffusers has no variable, so :func:`pipeline_loading_bar` switches it for the commands that load a pipeline.
    """
    for name in _LIBRARY_BAR_ENVS:
        if not enabled:
            os.environ.setdefault(name, "1")
        elif os.environ.get(name) == "1":
            del os.environ[name]  # --verbose wins (also over our own default from an earlier call in-process)
    for module, switch, env_module, env_name in _LIBRARY_BAR_SWITCHES:
        if module not in sys.modules:
            continue  # it reads the environment when imported
        if env_module is not None and getattr(sys.modules[env_module], env_name, None) is not None:
            continue  # the environment it was imported with has priority
        getattr(sys.modules[module], f"{'enable' if enabled else 'disable'}_{switch}")()


def pipeline_loading_bar(enabled: bool) -> None:
    """diffusers' "Loading pipeline components" bar on or off. diffusers reads no environment variable for it and
    importing it costs seconds, so :func:`main` calls this only for the commands that load a pipeline."""
    from diffusers.utils import logging as diffusers_logging

    diffusers_logging.enable_progress_bar() if enabled else diffusers_logging.disable_progress_bar()


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The top-level parser; only the ``selected`` command's module is imported to add its arguments."""
    parser = argparse.ArgumentParser(prog="vega-hf", description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=_positive_int, default=None, metavar="N",
                        help=f"torch CPU threads (default: ${THREADS_ENV}; else torch's own when $OMP_NUM_THREADS "
                             "is set; else the idle cores: the usable cores minus the 1-minute load average, at "
                             "least 1)")
    parser.add_argument("--verbose", action="store_true",
                        help="also show the libraries' own progress bars (pipeline loading, weights, dataset "
                             "generation, per-step denoising); by default each long job shows one bar, on a "
                             "terminal only")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        if name == selected:
            importlib.import_module(module).add_arguments(p)
    return parser


def selected_command(argv: list[str]) -> str | None:
    """The command named in ``argv``: the first word that is neither an option nor a global option's value."""
    skip = False
    for arg in argv:
        if skip:
            skip = False
        elif arg in _GLOBAL_VALUE_OPTIONS:
            skip = True
        elif not arg.startswith("-"):
            return arg if arg in COMMANDS else None
    return None


def _one_line(err: Exception) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(selected_command(argv))
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    library_progress_bars(args.verbose)
    if args.command in PIPELINE_COMMANDS:
        pipeline_loading_bar(args.verbose)
    try:
        _apply_num_threads(args.threads)
    except ValueError as err:
        parser.error(str(err))
    module = importlib.import_module(COMMANDS[args.command][0])
    try:
        return int(module.main(args) or 0)
    except ValueError as err:
        print(f"vega-hf {args.command}: error: {_one_line(err)}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
