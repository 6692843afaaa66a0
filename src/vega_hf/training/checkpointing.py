"""Resume state of a training run: ``output_dir/step_N`` checkpoint folders and the loop's counters."""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path

from ..utils.io import write_json_atomic

CHECKPOINT_PATTERN = re.compile(r"^step_(\d+)$")


@dataclass
class TrainState:
    """Where the run is: optimiser steps done, the epoch and the batches of it already consumed (the data
    position for ``skip_first_batches``), samples seen. Saved as ``train_state.json`` in each checkpoint."""

    step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0
    samples_seen: int = 0

    def save(self, path) -> None:
        write_json_atomic(path, asdict(self))

    @classmethod
    def load(cls, path) -> "TrainState":
        with open(path, encoding="utf-8") as f:
            return cls(**json.load(f))


def checkpoint_dir(output_dir, step: int) -> Path:
    return Path(output_dir) / "checkpoints" / f"step_{step:08d}"


def list_checkpoints(output_dir) -> list[Path]:
    """Complete checkpoints (those with a train_state.json, written last) in step order."""
    root = Path(output_dir) / "checkpoints"
    if not root.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in root.iterdir() if (m := CHECKPOINT_PATTERN.match(p.name))
             and (p / "train_state.json").is_file()]
    return [p for _, p in sorted(found)]


def resolve_resume(resume: str, output_dir) -> Path | None:
    """``training.resume`` -> the checkpoint folder to load, or None for a fresh start."""
    if resume == "none":
        return None
    if resume == "auto":
        found = list_checkpoints(output_dir)
        return found[-1] if found else None
    path = Path(resume)
    if not (path / "train_state.json").is_file():
        raise ValueError(f"training.resume: {resume!r} is not a checkpoint folder (no train_state.json)")
    return path
