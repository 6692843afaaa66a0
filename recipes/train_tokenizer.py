"""Train the embedded model's tokenizer: a byte-level BPE on the InstructScene-Sim instruction corpus and the
prompt template, with the special tokens at ids 0..6 (the layout VegaConfig.small()/tiny() expect).

    python recipes/train_tokenizer.py --sim-config default --vocab-size 1024 --out outputs/vega-sim/tokenizer
"""

from __future__ import annotations

import argparse
import sys

from vega_hf.training.assets import instruction_corpus, train_sim_tokenizer
from vega_hf.training.config import DataSection
from vega_hf.training.data import load_rows
from vega_hf.utils.io import atomic_dir


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sim-config", default="default", help="InstructSceneSim builder config")
    parser.add_argument("--data", default=None, help="a save_to_disk folder instead of the sim builder")
    parser.add_argument("--split", default="train")
    parser.add_argument("--vocab-size", type=int, default=1024)
    parser.add_argument("--out", required=True, help="folder for the tokenizer files")
    args = parser.parse_args(argv)
    data = DataSection(source="disk", path=args.data, split=args.split) if args.data else DataSection(
        source="sim", sim_config=args.sim_config, split=args.split)
    rows = load_rows(data)
    instructions = rows["instruction"]
    tok = train_sim_tokenizer(instructions, args.vocab_size)
    with atomic_dir(args.out) as tmp:  # an older tokenizer folder is replaced whole, or not at all
        tok.save_pretrained(tmp)
    corpus = instruction_corpus(instructions)
    lengths = [len(tok(t, add_special_tokens=False)["input_ids"]) for t in corpus]
    print(f"trained a {len(tok)}-token BPE on {len(corpus)} texts ({len(set(instructions))} distinct "
          f"instructions); prompt length {min(lengths)}-{max(lengths)} tokens; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
