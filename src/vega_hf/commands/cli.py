"""The ``vega-hf`` command line.

Each sub-command lives in the module that owns its job; this file only dispatches. A sub-command module
exposes ``add_arguments(parser)`` and ``main(args) -> int``; it is imported only when its command runs, so
``vega-hf --help`` stays fast and one broken optional dependency cannot break the other commands.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# command -> (module, help). Commands with their own sub-commands (sim, annotate, convert) define them in
# their module's add_arguments.
COMMANDS = {
    "demo": ("vega_hf.commands.demo", "plan held-out sim scenes for several instructions with the embedded model"),
    "plan": ("vega_hf.commands.plan", "plan one scene from image files and an instruction"),
    "sim": ("vega_hf.commands.sim", "InstructScene-Sim: preview scenes, build or export data"),
    "evaluate": ("vega_hf.commands.evaluate", "plan and score a dataset split (PDMS / EPDMS, instruction following)"),
    "annotate": ("vega_hf.commands.annotate", "annotate NAVSIM scenes with instructions (rule-based or VLM)"),
    "convert": ("vega_hf.commands.convert", "convert BAGEL-7B-MoT or Vega release checkpoints"),
}


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The top-level parser; only the ``selected`` command's module is imported to add its arguments."""
    parser = argparse.ArgumentParser(prog="vega-hf", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        if name == selected:
            importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    selected = next((a for a in argv if not a.startswith("-")), None)
    if selected not in COMMANDS:
        selected = None
    parser = build_parser(selected)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    module = importlib.import_module(COMMANDS[args.command][0])
    return int(module.main(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
