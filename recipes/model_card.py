"""(Re)generate a model card (``huggingface_hub.ModelCard``: metadata + model-index + body) from a run's
run_info.json and `vega-hf evaluate` summaries.

    python recipes/model_card.py --run-info src/vega_hf/assets/vega-sim/run_info.json \
        --evaluations model_cards/vega-sim.evaluations.json \
        --out model_cards/vega-sim.md --copy-to src/vega_hf/assets/vega-sim/README.md

The committed dataset cards get their front matter the same way (their prose body is kept):

    python recipes/model_card.py --dataset-cards model_cards

or, straight from evaluation runs (the first --eval is this model's own: its `vega` row becomes model-index):

    python recipes/model_card.py --run-info RUN/pipeline/run_info.json \
        --eval "vega-sim on the InstructScene-Sim test split=outputs/vega-sim/eval/summary.json" --out card.md
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vega_hf.training.cards import write_model_card
from vega_hf.utils.hub import check_card, with_metadata
from vega_hf.utils.io import atomic_write_text


def committed_dataset_cards() -> dict:
    """{file name in model_cards/: DatasetCard whose front matter that file carries}."""
    from vega_hf.commands.instructscene import dataset_card as navsim_card
    from vega_hf.sim.dataset import dataset_card as sim_card

    return {"instructscene-sim.md": sim_card(),
            "instructscene.md": navsim_card({"navtrain": "train", "navtest": "test"},
                                            pattern="{config}/data/{split}-*.parquet")}


def refresh_dataset_cards(folder) -> list:
    """Rewrite the front matter of the committed dataset cards in ``folder`` (bodies kept); returns paths."""
    out = []
    for name, card in committed_dataset_cards().items():
        out.append(with_metadata(card, Path(folder) / name))
        check_card(out[-1], kind="dataset")
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-info", default=None, help="the run's run_info.json (model card)")
    parser.add_argument("--dataset-cards", default=None, metavar="DIR",
                        help="instead: refresh the front matter of DIR/instructscene*.md")
    parser.add_argument("--eval", action="append", default=[], help="TITLE=path/to/summary.json (repeatable)")
    parser.add_argument("--evaluations", default=None,
                        help='a JSON file {"evaluations": {title: summary.json content}} (read before --eval)')
    parser.add_argument("--description", default=None)
    parser.add_argument("--out", default=None)
    parser.add_argument("--copy-to", action="append", default=[], help="also write the card here (repeatable)")
    args = parser.parse_args(argv)
    if args.dataset_cards is not None:
        for path in refresh_dataset_cards(args.dataset_cards):
            print(f"wrote {path}")
        return 0
    if args.run_info is None or args.out is None:
        parser.error("--run-info and --out are required (or --dataset-cards DIR)")
    evaluations = {}
    for item in args.eval:
        title, sep, path = item.rpartition("=")
        if not sep or not title:
            parser.error(f"--eval: expected TITLE=path, got {item!r}")
        evaluations[title] = path
    out = write_model_card(args.run_info, args.out, evaluations, args.description, args.evaluations)
    check_card(out)  # the Hub library parses it back (front matter, model-index)
    text = out.read_text(encoding="utf-8")
    for dest in args.copy_to:
        atomic_write_text(dest, text)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
