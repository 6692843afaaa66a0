"""The ablation study's data: the dataset, tokenizer and VAE of recipes/train_sim.sh (or the synthetic smoke
data), the first fraction of the training scenes, and the evenly spaced test examples every run shares."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .study import StudySettings


def prepare_assets(settings: StudySettings) -> Path:
    """The dataset, tokenizer and VAE of recipes/train_sim.sh (same commands, same folder; each reused when
    present), or the synthetic smoke data; returns the dataset folder (splits train, test)."""
    if settings.smoke:
        return _smoke_data(settings.out / "data" / "smoke")
    a, r = Path(settings.assets), Path(settings.recipes_dir)
    steps = [(a / "sim" / "dataset_dict.json", ["vega-hf", "sim", "build", "--config", "default", "--out",
                                                   str(a / "sim"), "--num-proc", "2"]),
             (a / "tokenizer" / "tokenizer.json", [sys.executable, str(r / "train_tokenizer.py"), "--data",
                                                   str(a / "sim"), "--vocab-size", "1024", "--out", str(a / "tokenizer")]),
             (a / "vae" / "config.json", [sys.executable, str(r / "train_vae.py"), "--data", str(a / "sim"),
                                          "--image-size", "128", "--steps", "800", "--batch-size", "16", "--lr",
                                          "2e-3", "--out", str(a / "vae")])]
    for done, command in steps:
        if not done.is_file():
            subprocess.run(command, check=True)
    return a / "sim"


def _smoke_data(path: Path) -> Path:
    """Synthetic rows (8 train, 2 test) and, beside them, the tiny VAE and the offline tokenizer, saved once so
    that every smoke run loads them instead of building its own."""
    from ...utils.io import atomic_dir

    if not (path / "dataset_dict.json").is_file():
        import datasets

        from ...testing_utils import synthetic_rows

        with atomic_dir(path) as tmp:
            datasets.DatasetDict({"train": synthetic_rows(8), "test": synthetic_rows(2, seed=1)}).save_to_disk(str(tmp))
    assets = path.parent / "smoke_assets"
    if not (assets / "vae" / "config.json").is_file():
        from ...models.vega.tokenization import offline_tokenizer
        from ...testing_utils import tiny_flux_vae

        with atomic_dir(assets) as tmp:
            tiny_flux_vae(0).save_pretrained(str(tmp / "vae"))
            offline_tokenizer(320).save_pretrained(str(tmp / "tokenizer"))
    return path


def training_data(root: Path, fraction: float, out: Path) -> Path:
    """``root`` itself, or a saved copy of the first ``fraction`` of its training scenes (by scene_id, in order)."""
    if fraction >= 1:
        return root
    dest = out / "data" / f"train_f{round(100 * fraction)}"
    if not (dest / "dataset_dict.json").is_file():
        import datasets

        from ...utils.io import atomic_dir

        train = datasets.load_from_disk(str(root))["train"]
        scenes = list(dict.fromkeys(train["scene_id"]))
        keep = set(scenes[:max(1, math.ceil(fraction * len(scenes)))])
        with atomic_dir(dest) as tmp:
            datasets.DatasetDict({"train": train.filter(lambda s: s in keep, input_columns="scene_id")}).save_to_disk(str(tmp))
    return dest


def test_examples(root: Path, count: int | None):
    """The test split, or ``count`` evenly spaced examples of it (the same for every run: paired comparisons)."""
    import datasets

    test = datasets.load_from_disk(str(root))["test"]
    if count is None or count >= len(test):
        return test
    return test.select(np.linspace(0, len(test) - 1, count).round().astype(int).tolist())
