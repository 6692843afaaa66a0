"""(Re)generate a model card from a run's run_info.json and `vega-hf evaluate` summaries.

    python recipes/model_card.py --run-info src/vega_hf/assets/vega-sim/run_info.json \
        --eval "vega-sim on the InstructScene-Sim test split=outputs/vega-sim/eval/summary.json" \
        --eval "no-world-model ablation (same budget)=outputs/vega-sim/eval_no_world_model/summary.json" \
        --out model_cards/vega-sim.md --copy-to src/vega_hf/assets/vega-sim/README.md
"""

from __future__ import annotations

import argparse
import shutil
import sys

from vega_hf.training.cards import write_model_card


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-info", required=True)
    parser.add_argument("--eval", action="append", default=[], help="TITLE=path/to/summary.json (repeatable)")
    parser.add_argument("--description", default=None)
    parser.add_argument("--out", required=True)
    parser.add_argument("--copy-to", action="append", default=[], help="also write the card here (repeatable)")
    args = parser.parse_args(argv)
    evaluations = {}
    for item in args.eval:
        title, sep, path = item.rpartition("=")
        if not sep or not title:
            raise ValueError(f"--eval: expected TITLE=path, got {item!r}")
        evaluations[title] = path
    out = write_model_card(args.run_info, args.out, evaluations, args.description)
    for dest in args.copy_to:
        shutil.copyfile(out, dest)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
