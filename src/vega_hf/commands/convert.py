"""``vega-hf convert bagel|vega --src DIR --out OUT``: release checkpoints -> VegaPipeline folders (offline)."""

from __future__ import annotations

import argparse
import json
import logging

from ..conversion.release import PAPER_ACT_SIZES


def _override(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--set expects KEY=VALUE (VALUE as JSON), got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value  # a bare string


def _overrides(pairs: list[tuple[str, object]]) -> dict:
    """The ``--set`` pairs as a dict; a key given twice is an error (the last would silently win)."""
    out = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"--set {key} is given twice ({out[key]!r} and {value!r}); give it once")
        out[key] = value
    return out


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--src", required=True, help="release folder (ema.safetensors, ae.safetensors, *_config.json, "
                                                 "tokenizer files)")
    p.add_argument("--out", required=True, help="new VegaPipeline folder (written atomically)")
    p.add_argument("--weights", default=None, help="model weights file inside --src if not ema.safetensors / "
                                                   "model.safetensors[.index.json]")
    p.add_argument("--dtype", default="keep", help="output dtype: keep (default; bf16 for BAGEL), bf16, fp16, fp32")
    p.add_argument("--max-shard-size", default="2GB",
                   help="largest output shard file (memory does not depend on it: tensors stream one at a time)")
    p.add_argument("--set", dest="overrides", action="append", type=_override, default=[], metavar="KEY=VALUE",
                   help="override a VegaConfig field, e.g. --set vae_image_max_size=256 (repeatable)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out folder that an earlier conversion wrote (anything else, or a "
                        "folder holding --src, is refused)")
    p.add_argument("--allow-non-finite", action="store_true",
                   help="convert tensors holding NaN / infinite values (with a warning) instead of refusing them")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="release", metavar="RELEASE", required=True)
    bagel = sub.add_parser("bagel", help="BAGEL-7B-MoT download; the act expert is created fresh")
    _common(bagel)
    bagel.add_argument("--act-hidden-size", type=int, default=PAPER_ACT_SIZES[0], help="act expert width (paper: 256)")
    bagel.add_argument("--act-intermediate-size", type=int, default=PAPER_ACT_SIZES[1],
                       help="act expert MLP width (paper: 1024)")
    bagel.add_argument("--seed", type=int, default=0, help="seed of the fresh act-expert initialisation")
    _common(sub.add_parser("vega", help="the authors' Vega release (BAGEL layout + _moe_act expert)"))


def main(args: argparse.Namespace) -> int:
    from ..conversion.bagel import convert_bagel
    from ..conversion.vega import convert_vega

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    kwargs = dict(weights=args.weights, dtype=args.dtype, max_shard_size=args.max_shard_size,
                  overrides=_overrides(args.overrides), overwrite=args.overwrite,
                  allow_non_finite=args.allow_non_finite)
    if args.release == "bagel":
        result = convert_bagel(args.src, args.out, act_sizes=(args.act_hidden_size, args.act_intermediate_size),
                               seed=args.seed, **kwargs)
    else:
        result = convert_vega(args.src, args.out, **kwargs)
    plan = result.plan
    print(f"wrote {result.out}: {len(plan.renames)} tensors converted, {len(plan.fresh)} created fresh, "
          f"{len(plan.dropped)} dropped, {len(result.shard_files)} model files, {_size(result.total_bytes)}; "
          f"peak tensor memory {_size(result.peak_live_bytes)}")
    return 0


def _size(n: int) -> str:
    return f"{n / 2**30:.2f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"
