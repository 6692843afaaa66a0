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
"""

from __future__ import annotations

from dataclasses import dataclass, field

import datasets

from vega_hf.data.schema import example_features
from vega_hf.sim.config import SimConfig

TEST_SEED_START = 10_000_000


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
            self.version = datasets.Version("1.0.0")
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

    VERSION = datasets.Version("1.0.0")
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
            description="InstructScene-Sim: procedural driving scenes with instruction-conditioned expert "
                        "futures (vega-hf). See model_cards/instructscene-sim.md.",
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


def build(config_name: str = "default", output_dir: str | None = None, cache_dir: str | None = None,
          num_proc: int | None = None, **overrides):
    """Build the dataset (``overrides`` go to :class:`InstructSceneSimConfig`) and return the DatasetDict;
    with ``output_dir`` (which must not exist or be empty) it is also written there with ``save_to_disk``,
    into a temporary sibling folder first and renamed at the end, so no half-written folder is left."""
    import os
    import shutil
    import tempfile

    if output_dir is not None and os.path.isdir(output_dir) and os.listdir(output_dir):
        raise ValueError(f"output_dir must not exist or be empty, got {output_dir!r}")
    builder = InstructSceneSim(config_name=config_name, cache_dir=cache_dir, **overrides)
    builder.download_and_prepare(num_proc=num_proc)
    ds = builder.as_dataset()
    if output_dir is not None:
        parent = os.path.dirname(os.path.abspath(output_dir))
        os.makedirs(parent, exist_ok=True)
        tmp = tempfile.mkdtemp(prefix=".instructscene-sim-", dir=parent)
        try:
            ds.save_to_disk(tmp)
            if os.path.isdir(output_dir):
                os.rmdir(output_dir)
            os.replace(tmp, output_dir)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return ds
