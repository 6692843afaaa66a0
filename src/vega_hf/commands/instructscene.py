"""``vega-hf instructscene build``: the InstructScene examples of a NAVSIM split as Parquet shards.

    vega-hf instructscene build --data-dir R --config navtest --annotations navtest_vlm.jsonl --out DIR
    vega-hf instructscene build ... --ray-address auto --num-workers 16      # the same files, on Ray

The split's log files are cut into shards of ``--logs-per-shard`` logs; shard ``i`` becomes
``DIR/data/<split>-<i>-of-<n>.parquet`` (the features of :func:`vega_hf.data.schema.example_features`), so
``datasets.load_dataset(DIR, split=<split>)`` and ``vega-hf evaluate --dataset DIR`` read the folder. Each shard
file is written atomically and then recorded in ``DIR/shards.jsonl`` (its rows, tokens and scan counts): a run
started again with the same settings skips the recorded shards, and ``DIR/manifest.json`` holds the settings
and, once every shard is in, the totals. A token already produced by an earlier shard is dropped (one reader
over the whole split would skip it too). With ``--ray-address`` the shards are built by Ray workers and written
here in shard order, so the files are byte for byte those of one process. ``--data-dir`` and the annotation
files must be readable at the same path on every node.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .ray_options import add_ray_arguments, ray_workers

CONFIGS = ("navtrain", "navtest", "navmini", "custom")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="instructscene_command", metavar="COMMAND", required=True)
    b = sub.add_parser("build", help="build InstructScene from a NAVSIM / OpenScene tree into Parquet shards")
    b.add_argument("--data-dir", required=True, help="OpenScene data root (navsim_logs/, sensor_blobs/)")
    b.add_argument("--config", default="navtest", choices=CONFIGS, help="NAVSIM split (custom: --split + filter)")
    b.add_argument("--split", default=None, help="OpenScene data split for --config custom (trainval, test, mini)")
    b.add_argument("--scene-filter", default=None, help="scene-filter YAML or token file")
    b.add_argument("--annotations", nargs="*", default=None, help="annotation JSONL files (merged per token)")
    b.add_argument("--instruction-source", default="mixture",
                   help="rule_based, vlm, default, mixture or annotation (see vega_hf.data.instructscene)")
    b.add_argument("--image-size", default="256x144", help="stored frame size WxH")
    b.add_argument("--seed", type=int, default=0, help="instruction draw seed (per token)")
    b.add_argument("--logs-per-shard", type=int, default=1, help="log files per shard (the unit of work and resume)")
    b.add_argument("--out", required=True, help="output folder")
    b.add_argument("--no-progress", action="store_true",
                   help="no progress bar (by default one bar in shards, shown only on a terminal)")
    add_ray_arguments(b)


def _config_kwargs(args) -> dict:
    try:
        w, h = (int(v) for v in args.image_size.lower().split("x"))
    except ValueError:
        raise ValueError(f"--image-size must look like 256x144, got {args.image_size!r}") from None
    kwargs = {"name": args.config, "data_dir": str(Path(args.data_dir).resolve()), "scene_filter": args.scene_filter,
              "annotations": [str(Path(a).resolve()) for a in args.annotations or []] or None,
              "instruction_source": args.instruction_source, "image_size": [w, h], "seed": args.seed}
    kwargs["split"] = args.split if args.config == "custom" else args.config
    if args.config == "custom" and not args.split:
        raise ValueError("--split: --config custom needs the OpenScene data split (trainval, test or mini)")
    return kwargs


def _make_config(kwargs: dict):
    from ..data.instructscene import InstructSceneConfig

    config = InstructSceneConfig(**{**kwargs, "image_size": tuple(kwargs["image_size"])})
    config.validate()
    return config


class ShardWorker:
    """Builds the examples of a shard of log files (annotations read once per worker)."""

    def __init__(self, config_kwargs: dict):
        from ..data.annotations import read_annotations

        self.config = _make_config(config_kwargs)
        paths = self.config.annotation_paths()
        self.annotations = read_annotations(paths) if paths else {}

    def run(self, log_paths) -> dict:
        """-> {"examples": [example dict], "stats": scan counts} of ``log_paths`` in log order."""
        from ..data.instructscene import iter_examples

        stats: dict = {}
        examples = [ex for _, ex in iter_examples(self.config, log_paths, self.annotations, stats_out=stats)]
        return {"examples": examples, "stats": stats}


def _log_shards(kwargs: dict, logs_per_shard: int) -> list[list[str]]:
    from ..data.navsim import NavsimReader, split_paths
    from ..distributed.ray_pool import shard_list

    if logs_per_shard < 1:
        raise ValueError(f"--logs-per-shard: expected >= 1, got {logs_per_shard}")
    data_split, scene_filter = split_paths(kwargs["data_dir"], kwargs["split"], kwargs["scene_filter"])
    logs = NavsimReader(kwargs["data_dir"], data_split, scene_filter, camera_frames=()).log_paths()
    return shard_list([str(p) for p in logs], logs_per_shard)


def _write_parquet(examples: list, path: Path) -> None:
    import datasets

    from ..data.schema import example_features
    from ..utils.io import atomic_path

    features = example_features()
    ds = (datasets.Dataset.from_list(examples, features=features) if examples
          else datasets.Dataset.from_dict({k: [] for k in features}, features=features))
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        ds.to_parquet(str(tmp))


def _read_done(record_path: Path, out: Path) -> dict[int, dict]:
    from ..data.annotations import AnnotationWriter

    AnnotationWriter(record_path).close()  # creates the file and cuts a torn last line
    done = {}
    for raw in record_path.read_text().splitlines():
        d = json.loads(raw)
        if (out / d["file"]).is_file():
            done.setdefault(int(d["shard"]), d)
    return done


def build(args) -> dict:
    """Build (or finish) the shards of ``args`` into ``args.out``; returns the manifest."""
    from ..data.annotations import AnnotationWriter
    from ..data.instructscene import HF_SPLIT
    from ..utils.io import write_json_atomic

    workers = ray_workers(args)
    kwargs = _config_kwargs(args)
    _make_config(kwargs)  # bad settings fail here, before any work
    shards = _log_shards(kwargs, args.logs_per_shard)
    out = Path(args.out)
    settings = {**kwargs, "logs_per_shard": args.logs_per_shard, "shards": len(shards)}
    manifest_path, record_path = out / "manifest.json", out / "shards.jsonl"
    if manifest_path.is_file():
        old = json.loads(manifest_path.read_text()).get("settings")
        if old != json.loads(json.dumps(settings)):
            raise ValueError(f"--out: {str(out)!r} holds a build with other settings ({old}); use another folder")
    else:
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(manifest_path, {"settings": settings})
    split = HF_SPLIT.get(kwargs["split"], "train")
    name = lambda i: f"data/{split}-{i:05d}-of-{len(shards):05d}.parquet"
    done = _read_done(record_path, out)
    if sorted(done) != list(range(len(done))):  # shards are written in order: the done ones are a prefix
        raise ValueError(f"--out: shard files of {str(out)!r} are missing ({sorted(done)} recorded); use a new folder")
    emitted = {t for d in done.values() for t in d["tokens"]}
    todo = [i for i in range(len(shards)) if i not in done]
    if args.ray_address is None:
        worker = ShardWorker(kwargs) if todo else None
        results = ((i, worker.run(shards[i])) for i in todo)
    else:
        from ..distributed.ray_pool import ordered_map

        results = ((todo[k], r) for k, r in ordered_map(ShardWorker, (kwargs,), (shards[i] for i in todo),
                                                        address=args.ray_address, num_workers=workers,
                                                        actors=False))
    from tqdm.auto import tqdm

    bar = tqdm(total=len(shards), initial=len(done), desc="InstructScene shards", unit="shard",
               disable=True if args.no_progress else None)
    with AnnotationWriter(record_path) as writer:
        for i, result in results:
            # Shards arrive in order, so `emitted` holds the tokens of every earlier shard, and only those.
            examples = [ex for ex in result["examples"] if ex["token"] not in emitted]
            dropped = len(result["examples"]) - len(examples)
            _write_parquet(examples, out / name(i))
            tokens = [ex["token"] for ex in examples]
            record = {"shard": i, "file": name(i), "logs": [Path(p).name for p in shards[i]], "rows": len(tokens),
                      "duplicates_dropped": dropped, "stats": result["stats"], "tokens": tokens}
            writer.write_line(json.dumps(record, separators=(",", ":")))
            writer.flush()
            done[i] = record
            emitted.update(tokens)
            bar.update(1)
    bar.close()
    totals: dict = {"rows": sum(d["rows"] for d in done.values()),
                    "duplicates_dropped": sum(d["duplicates_dropped"] for d in done.values())}
    for d in done.values():
        for key, value in d["stats"].items():
            totals[key] = totals.get(key, 0) + value
    manifest = {"settings": settings, "split": split, "files": [name(i) for i in range(len(shards))], "totals": totals}
    write_json_atomic(manifest_path, manifest)
    write_card(out, manifest)
    return manifest


CARD_BODY = """# InstructScene (NAVSIM), split `{split}`

NAVSIM scenes paired with driving instructions in the vega-hf example schema (`vega_hf.data.schema`),
written by `vega-hf instructscene build`: {rows:,} examples in {files} Parquet shards (`data/`), built with
the settings in `manifest.json` (per-shard rows, tokens and skip counts: `shards.jsonl`). The images and poses
come from NAVSIM / OpenScene and are under the nuPlan licence; the full card (schema, scene selection,
rebuilding) is `model_cards/instructscene.md` in the vega-hf repository. Load with
`datasets.load_dataset("parquet", data_dir=this_folder + "/data")`.
"""


def dataset_card(splits: dict, rows: int | None = None, pattern: str = "data/{split}-*.parquet", body: str = ""):
    """The ``huggingface_hub.DatasetCard`` of InstructScene: nuPlan licence (``other``), task, tags, size
    category (``rows``; default the paper's navtrain size) and ``configs``: one per ``{config: split}`` of
    ``splits``, its files at ``pattern`` (``{config}`` and ``{split}`` filled in)."""
    from ..utils.hub import dataset_card as card
    from ..utils.hub import size_category, split_files

    if not isinstance(splits, dict) or not splits:
        raise ValueError(f"splits: expected {{config name: split}}, got {splits!r}")
    configs = [split_files((split,), pattern.replace("{config}", c), c) for c, split in splits.items()]
    return card(body, pretty_name="InstructScene (NAVSIM)", license="other", license_name="nuplan",
                size_categories=[size_category(85_109 if rows is None else rows)], configs=configs,
                tags=["navsim", "nuplan", "autonomous-driving"], source_datasets=["extended"])


def write_card(out: Path, manifest: dict) -> Path:
    """``out/README.md``: the build's dataset card (front matter with its split files, and a short body)."""
    from ..utils.io import atomic_write_text

    rows, split = manifest["totals"]["rows"], manifest["split"]
    body = CARD_BODY.format(split=split, rows=rows, files=len(manifest["files"]))
    return atomic_write_text(out / "README.md", str(dataset_card({"default": split}, rows, body=body)))


def main(args) -> int:
    manifest = build(args)
    t = manifest["totals"]
    print(f"wrote {t['rows']} examples in {len(manifest['files'])} shards to {args.out} (split "
          f"{manifest['split']!r}); counts: {', '.join(f'{k}={v}' for k, v in t.items())}")
    return 0
