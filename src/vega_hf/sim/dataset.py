"""``InstructSceneSim``: the ``datasets`` builder of InstructScene-Sim (datasets >= 4: no loading script).

Usage::

    from vega_hf.sim.dataset import InstructSceneSim
    builder = InstructSceneSim(config_name="tiny", cache_dir="/tmp/hf")
    builder.download_and_prepare(num_proc=2)
    train = builder.as_dataset("train")            # or builder.as_streaming_dataset("train")

Each scene seed yields one row per feasible intent (plus sometimes a default-instruction row), see
:mod:`vega_hf.sim.examples`; the features are exactly :func:`vega_hf.data.schema.example_features`.
Train and test use disjoint seed ranges (train ``[train_seed_start, +num_train_scenes)``, test from
``test_seed_start`` = 10,000,000 by default). Images are rendered at the config's size (256x144 by
default, 64x36 for ``tiny``). A config's content is part of its name hash and the generator's source hash is
part of the cache path, so changing a field or the code rebuilds.

Data versions (``DATA_VERSION``; rows of one version are the same on every machine):

- 1.1.0 (issue 20): a row's ``labels`` and its rule-based instruction are read off the plan horizon (+0.5 ...
  +4.0 s, the 8 poses a plan covers and the instruction-following metric labels), not off the 5 s future; the
  expert's intents are judged on that horizon too (a turn shows >= 0.7 rad by +4 s, a stop stands still by
  +4 s, "go straight" crosses the line by +4 s), so some stops and turns that only the 5th second showed are
  no longer offered; the annotator no longer reads the start of a junction turn as a lane change. The expert's
  4 s future satisfies its own row's labels and intent on 100 % of the 789 rows of the 200 default test scenes
  (87.8 % in 1.0.0). ``poses`` still hold 10 future poses (+5 s).
- 1.0.0: first release.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import datasets

from vega_hf.data.schema import example_features
from vega_hf.sim.config import SimConfig

TEST_SEED_START = 10_000_000
DATA_VERSION = "1.1.0"  # see the module docstring for what each version changed


@dataclass
class InstructSceneSimConfig(datasets.BuilderConfig):
    """Sizes, seed ranges and the :class:`SimConfig` fields to override (``sim`` dict)."""

    num_train_scenes: int = 2000
    num_test_scenes: int = 200
    train_seed_start: int = 0
    test_seed_start: int = TEST_SEED_START
    sim: dict = field(default_factory=dict)

    def __post_init__(self):
        super().__post_init__()
        if str(self.version) == "0.0.0":
            self.version = datasets.Version(DATA_VERSION)
        if self.num_train_scenes < 0 or self.num_test_scenes < 0:
            raise ValueError("num_train_scenes and num_test_scenes must be >= 0")
        train = range(self.train_seed_start, self.train_seed_start + self.num_train_scenes)
        test = range(self.test_seed_start, self.test_seed_start + self.num_test_scenes)
        if train and test and max(train.start, test.start) < min(train.stop, test.stop):
            raise ValueError(f"train seeds {train} and test seeds {test} must not overlap")
        SimConfig(**self.sim)  # validates the overrides

    def sim_config(self) -> SimConfig:
        return SimConfig(**self.sim)


def source_hash() -> str:
    """Hash of the generator's source (sim package, annotator, schema): part of the cache path, so a changed
    generator never serves rows cached by an older one (datasets does not notice changed code by itself)."""
    import hashlib
    from pathlib import Path

    root = Path(__file__).resolve().parent
    files = sorted(root.glob("*.py")) + [root.parent / "data" / "instructions.py", root.parent / "data" / "schema.py"]
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


class InstructSceneSim(datasets.GeneratorBasedBuilder):
    """InstructScene-Sim scenes as (scene, instruction) rows in the shared example schema."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("hash", source_hash())
        super().__init__(*args, **kwargs)

    VERSION = datasets.Version(DATA_VERSION)
    BUILDER_CONFIG_CLASS = InstructSceneSimConfig
    BUILDER_CONFIGS = [
        InstructSceneSimConfig(name="tiny", num_train_scenes=8, num_test_scenes=4,
                               sim={"image_width": 64, "image_height": 36},
                               description="8 + 4 scenes at 64x36, for tests"),
        InstructSceneSimConfig(name="small", num_train_scenes=200, num_test_scenes=50,
                               description="200 + 50 scenes at 256x144"),
        InstructSceneSimConfig(name="default", num_train_scenes=2000, num_test_scenes=200,
                               description="2000 + 200 scenes at 256x144"),
    ]
    DEFAULT_CONFIG_NAME = "default"
    DEFAULT_WRITER_BATCH_SIZE = 64

    def _info(self) -> datasets.DatasetInfo:
        return datasets.DatasetInfo(
            description=f"InstructScene-Sim {DATA_VERSION}: procedural driving scenes with instruction-conditioned "
                        "expert futures (vega-hf); labels and instructions describe the 4 s plan horizon. See "
                        "model_cards/instructscene-sim.md.",
            features=example_features(),
        )

    def _split_generators(self, dl_manager):
        cfg = self.config
        train = list(range(cfg.train_seed_start, cfg.train_seed_start + cfg.num_train_scenes))
        test = list(range(cfg.test_seed_start, cfg.test_seed_start + cfg.num_test_scenes))
        return [
            datasets.SplitGenerator(name=datasets.Split.TRAIN, gen_kwargs={"seeds": train}),
            datasets.SplitGenerator(name=datasets.Split.TEST, gen_kwargs={"seeds": test}),
        ]

    def _generate_examples(self, seeds):
        from vega_hf.sim.scene import generate_scene

        sim_cfg = self.config.sim_config()
        for seed in seeds:
            scene = generate_scene(seed, sim_cfg)
            for i, row in enumerate(scene.to_examples()):
                yield f"{seed}-{i}", row


CARD_BODY = """# InstructScene-Sim ({config})

Procedural driving scenes with instruction-conditioned expert futures, in the example schema of vega-hf
(`vega_hf.data.schema.example_features()`), written by `vega_hf.sim.dataset.build` (config `{config}`:
{description}; {rows}; data version {version}). Every scene is generated from its integer seed and is the same
on every machine. Since data version 1.1.0 a row's `labels` and instruction describe the expert's future over
the 4 s plan horizon (8 poses, the horizon the instruction-following metric labels), so the expert follows its
own instruction on every row; 1.0.0 read them off 5 s (87.8 % of the default test rows agreed).
The full dataset card (world, intents, expert, annotator, measured properties, limits) is
`model_cards/instructscene-sim.md` in the vega-hf repository. Load this folder with
`datasets.load_from_disk(folder)`.
"""


def dataset_card(config_names=("tiny", "small", "default"), num_rows: dict | None = None,
                 pattern: str = "{config}/{split}/*.arrow", body: str = ""):
    """The ``huggingface_hub.DatasetCard`` of InstructScene-Sim: licence, task, tags, size categories and one
    ``configs`` entry per builder config (``pattern``: where a config's split files lie in the repo).

    ``num_rows``: {config: rows} when known (a build), else the configs' nominal sizes (~3.7 rows a scene)."""
    from ..utils.hub import dataset_card as card
    from ..utils.hub import size_category, split_files

    known = {c.name: c for c in InstructSceneSim.BUILDER_CONFIGS}
    unknown = [c for c in config_names if c not in known and not (num_rows and c in num_rows)]
    if unknown:
        raise ValueError(f"config_names: unknown configs {unknown} (have {sorted(known)})")

    def rows(name):
        if num_rows and name in num_rows:
            return int(num_rows[name])
        return round(3.7 * (known[name].num_train_scenes + known[name].num_test_scenes))

    sizes = sorted({size_category(rows(c)) for c in config_names})
    configs = [split_files(("train", "test"), pattern.replace("{config}", c), c) for c in config_names]
    return card(body, pretty_name="InstructScene-Sim", size_categories=sizes, configs=configs,
                tags=["synthetic", "simulation", "world-model"], source_datasets=["original"])


def build(config_name: str = "default", output_dir: str | None = None, cache_dir: str | None = None,
          num_proc: int | None = None, **overrides):
    """Build the dataset (``overrides`` go to :class:`InstructSceneSimConfig`) and return the DatasetDict;
    with ``output_dir`` (which must not exist or be empty) it is also written there with ``save_to_disk``
    plus a dataset card (``README.md``, see :func:`dataset_card`), into a temporary sibling folder first and
    swapped in at the end (:func:`vega_hf.utils.io.atomic_dir`), so no half-written folder is left."""
    import os

    from ..utils.io import atomic_dir

    if output_dir is not None and os.path.isdir(output_dir) and os.listdir(output_dir):
        raise ValueError(f"output_dir must not exist or be empty, got {output_dir!r}")
    builder = InstructSceneSim(config_name=config_name, cache_dir=cache_dir, **overrides)
    builder.download_and_prepare(num_proc=num_proc)
    ds = builder.as_dataset()
    if output_dir is not None:
        n = sum(len(split) for split in ds.values())
        body = CARD_BODY.format(config=config_name, description=builder.config.description or "custom",
                                version=DATA_VERSION,
                                rows=", ".join(f"{name} {len(split):,} rows" for name, split in ds.items()))
        card = dataset_card((config_name,), {config_name: n}, pattern="{split}/*.arrow", body=body)
        with atomic_dir(output_dir) as tmp:
            ds.save_to_disk(str(tmp))
            card.save(os.path.join(tmp, "README.md"))
    return ds
