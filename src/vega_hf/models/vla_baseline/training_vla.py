"""A small resumable training loop for the VLA baseline: AdamW and the same learning-rate schedule as the Vega
recipe (:func:`vega_hf.training.components.build_scheduler`), the same steps and batch size as the Vega arms.

Batch ``k`` is drawn from ``numpy.random.default_rng([seed, k])`` (without replacement), so the data order does
not depend on where a run was resumed. Every ``checkpoint_every`` steps the folder ``checkpoint/`` is swapped in
atomically: the weights as ``model.safetensors`` and the optimiser, schedule and step as ``training_state.pt``
(tensors and plain values only, loaded with ``weights_only=True``, as accelerate's optimiser files in the Vega
loop); a run started again resumes from it. The trained model is saved with its
tokenizer to ``<output_dir>/model`` and ``train_log.jsonl`` holds a row every ``log_every`` steps (the Vega loop's
format: step, loss, action_loss, lr, seconds).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .modeling_vla import VlaBaselineModel, example_item


@dataclass
class VlaTrainSettings:
    steps: int
    batch_size: int = 8
    lr: float = 1e-3
    warmup_steps: int = 0
    schedule: str = "cosine"
    seed: int = 0
    checkpoint_every: int = 500
    log_every: int = 25
    max_grad_norm: float = 1.0
    output_dir: str = "outputs/vla"


def _batch(model, rows, indices):
    from ..vega import action_space

    items = [example_item(rows[int(i)], model.config) for i in indices]
    inputs = model.encode([it["frames"] for it in items], [it["instruction"] for it in items])
    past = torch.as_tensor(np.stack([it["past"] for it in items]))
    inputs["past_actions"] = action_space.normalise(past, model.config).float()
    inputs["labels"] = torch.as_tensor(np.stack([it["target"] for it in items]), dtype=torch.float32)
    return inputs


def _save_checkpoint(folder: Path, model, optimizer, scheduler, step: int) -> None:
    from safetensors.torch import save_model

    from ...utils.io import atomic_dir

    with atomic_dir(folder) as tmp:  # a killed run leaves the previous checkpoint (and no stray temp folder)
        save_model(model, str(tmp / "model.safetensors"))  # save_model: tied weights are stored once
        torch.save({"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "step": step},
                   tmp / "training_state.pt")


def _load_checkpoint(folder: Path, model, optimizer, scheduler) -> int:
    """Restore a :func:`_save_checkpoint` folder into the live objects; returns its step."""
    from safetensors.torch import load_model

    missing, unexpected = load_model(model, str(folder / "model.safetensors"))
    if missing or unexpected:
        raise ValueError(f"checkpoint: {folder} does not fit this model (missing {missing}, unexpected {unexpected})")
    state = torch.load(folder / "training_state.pt", weights_only=True)
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    return int(state["step"])


def train_vla(model: VlaBaselineModel, rows, settings: VlaTrainSettings, should_stop=None) -> dict:
    """Train ``model`` (tokenizer attached) on ``rows`` (example schema); returns {"step", "seconds",
    "stopped_early", "model_dir"}. ``should_stop(step) -> bool`` is asked after every step (tests interrupt
    with it); an interrupted run keeps its checkpoints but saves no model."""
    from ...training.components import build_scheduler
    from ...training.config import ScheduleSection
    from ...utils.io import atomic_dir

    out = Path(settings.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(settings.seed)
    optimizer = torch.optim.AdamW(model.parameters(), lr=settings.lr, betas=(0.9, 0.95), weight_decay=0.0)
    scheduler = build_scheduler(optimizer, ScheduleSection(settings.schedule, settings.warmup_steps), settings.steps)
    ckpt, step = out / "checkpoint", 0
    if (ckpt / "training_state.pt").is_file():
        step = _load_checkpoint(ckpt, model, optimizer, scheduler)
    model.train()
    start, n = time.perf_counter(), len(rows)
    while step < settings.steps:
        indices = np.random.default_rng([settings.seed, step]).choice(n, min(settings.batch_size, n), replace=False)
        loss = model(**_batch(model, rows, indices)).loss
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), settings.max_grad_norm)
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad(set_to_none=True)
        step += 1
        if step % settings.log_every == 0 or step == settings.steps:
            value = float(loss.detach())
            row = {"step": step, "loss": value, "action_loss": value, "image_loss": math.nan,
                   "lr": scheduler.get_last_lr()[0], "seconds": round(time.perf_counter() - start, 2)}
            with open(out / "train_log.jsonl", "a", encoding="utf-8") as f:
                f.write(json.dumps(row) + "\n")
        if step % settings.checkpoint_every == 0 or step == settings.steps:
            _save_checkpoint(ckpt, model, optimizer, scheduler, step)
        if should_stop is not None and should_stop(step):
            return {"step": step, "seconds": time.perf_counter() - start, "stopped_early": True, "model_dir": None}
    model.eval()
    with atomic_dir(out / "model") as tmp:
        model.save_pretrained(str(tmp))
    return {"step": step, "seconds": time.perf_counter() - start, "stopped_early": False,
            "model_dir": str(out / "model")}
