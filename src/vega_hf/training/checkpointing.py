"""Resume state of a training run: ``output_dir/step_N`` checkpoint folders, the loop's counters, and the checks
that a checkpoint can be resumed exactly.

An exact resume needs every part of the checkpoint: weights, optimiser, schedule, RNG states, EMA and the data
position. accelerate's ``load_state`` raises on most unreadable parts, with an error that does not name the file,
and only logs "Could not load random states" and goes on when ``random_states_<i>.pkl`` is missing or broken.
:func:`check_readable`, :func:`read_rng_state` and :func:`check_rng_restored` turn each of those into a
:class:`CheckpointError` naming the file. Files are parsed only with accelerate's own weights-only loader.
"""

from __future__ import annotations

import contextlib
import json
import pickle
import random
import re
import zipfile
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch

from ..utils.io import write_json_atomic

CHECKPOINT_PATTERN = re.compile(r"^step_(\d+)$")
RNG_KEYS = ("random_state", "numpy_random_seed", "torch_manual_seed")  # what accelerate's save_state always writes
ADVICE = ("repair the file, or delete the checkpoint folder (training.resume=auto then takes the one before it), "
          "or start over with training.resume=none")


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed exactly: a part is missing, unreadable or does not fit the run.
    Training on without that part would quietly break the promised exact resume, so the run stops."""


@contextlib.contextmanager
def reading(path, what: str):
    """Any failure inside the block becomes a :class:`CheckpointError` naming ``path`` and ``what`` it holds."""
    try:
        yield
    except CheckpointError:
        raise
    except FileNotFoundError:
        raise CheckpointError(f"{path} is missing (the checkpoint's {what}): {ADVICE}") from None
    except Exception as err:  # whatever a truncated or overwritten file makes the reader raise
        if isinstance(err, _Unreadable):
            detail = str(err)
        elif isinstance(err, pickle.UnpicklingError):  # torch's own text suggests weights_only=False: not here
            detail = "its pickle is damaged or holds objects the weights-only loader refuses"
        else:
            detail = f"{type(err).__name__}: {str(err).strip().splitlines()[0][:200] if str(err).strip() else ''}"
        raise CheckpointError(f"{path} cannot be read (the checkpoint's {what}; {detail}): {ADVICE}") from err


class _Unreadable(ValueError):
    """Raised inside :func:`reading` with a reason of our own (shown without an exception name)."""


def _load_torch(path: Path, **kwargs):
    """A ``torch.save`` file through accelerate's loader (``weights_only=True``: the unpickler ``load_state``
    uses, numpy RNG arrays allowed and nothing else)."""
    from accelerate.utils import load

    if not path.is_file():
        raise FileNotFoundError(path)
    if not zipfile.is_zipfile(path):  # torch.save writes a zip; a cut or overwritten file has lost its directory
        raise _Unreadable("not a torch.save archive (no zip directory at its end): truncated or overwritten")
    return load(str(path), **kwargs)


def check_readable(path, what: str) -> None:
    """Parse a checkpoint file before ``load_state`` does, so a broken one fails naming itself. Only the
    structure is read: safetensors headers, and torch pickles with tensors memory-mapped (cheap even for a 7B
    optimiser state). Tensor bytes carry no checksum, so damage inside them is beyond any check."""
    path = Path(path)
    with reading(path, what):
        if path.suffix != ".safetensors":
            _load_torch(path, map_location="cpu", mmap=True)
            return
        from safetensors import safe_open

        if not path.is_file():
            raise FileNotFoundError(path)
        with safe_open(str(path), framework="pt") as f:
            f.keys()


def read_rng_state(path) -> dict:
    """The RNG states of ``random_states_<i>.pkl``, read as ``load_state`` reads them (weights only), checked
    to hold what ``save_state`` writes."""
    path = Path(path)
    with reading(path, "random number generator states"):
        states = _load_torch(path)
    missing = [k for k in RNG_KEYS if not isinstance(states, dict) or k not in states]
    if missing:
        raise CheckpointError(f"{path} holds no {missing} (expected the random number generator states "
                              f"accelerate's save_state writes): {ADVICE}")
    return states


def check_rng_restored(path, states: dict) -> None:
    """Compare the live generators with ``states`` (read from ``path``) after ``load_state``: it catches and logs
    any failure to apply them, e.g. a state torch refuses or a device count that changed."""
    from accelerate.utils import get_torch_accelerator_backend

    live = {"random_state": random.getstate(), "numpy_random_seed": np.random.get_state(),
            "torch_manual_seed": torch.get_rng_state()}
    device_type, _ = get_torch_accelerator_backend()
    key = f"torch_{device_type}_manual_seed"
    if device_type is not None and key in states:  # the device generators load_state restores
        module = torch.get_device_module(device_type)
        live[key] = module.get_rng_state_all() if isinstance(states[key], (list, tuple)) else module.get_rng_state()
    bad = [k for k in live if not _same(live[k], states[k])]
    if bad:
        raise CheckpointError(f"{path}: the random number generator states {bad} were not restored by accelerate's "
                              f"load_state (it logs and goes on), so the resumed run would not be exact: {ADVICE}")


def _same(a, b) -> bool:
    """Equality of RNG states: nested tuples / lists of numbers, numpy arrays and byte tensors."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.dtype == b.dtype
                and a.shape == b.shape and torch.equal(a.cpu(), b.cpu()))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return bool(np.array_equal(a, b))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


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
        """Read ``train_state.json``; a :class:`CheckpointError` naming it unless it holds exactly the fields,
        as integers >= 0."""
        path = Path(path)
        with reading(path, "training position"):
            data = json.loads(path.read_text(encoding="utf-8"))
        names = [f.name for f in fields(cls)]
        if not isinstance(data, dict) or sorted(data) != sorted(names):
            shown = sorted(data) if isinstance(data, dict) else type(data).__name__
            raise CheckpointError(f"{path}: expected a JSON object with the keys {names}, got {shown}: {ADVICE}")
        bad = {k: v for k, v in data.items() if isinstance(v, bool) or not isinstance(v, int) or v < 0}
        if bad:
            raise CheckpointError(f"{path}: {sorted(bad)} must be integers >= 0, got {bad}: {ADVICE}")
        return cls(**data)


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
