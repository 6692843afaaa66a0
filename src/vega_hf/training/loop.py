"""The fine-tuning loop behind ``accelerate launch recipes/finetune.py --config ...``.

One optimiser step, per process: take ``training.batch_size`` items from the (sharded, seeded) loader, split
them into ``gradient_accumulation_steps`` packs, run ``model(pack, generator=g).loss`` on each (gradients
synchronised on the last pack only), clip, step AdamW and the schedule, update the EMA. Every
``checkpoint_every`` steps: ``accelerator.save_state`` (model, optimiser, schedule, RNG) plus ``ema.safetensors``
and ``train_state.json`` (step, epoch, batches consumed: the data position), the latter written last so only
complete checkpoints are resumed. Resume: ``load_state`` + ``skip_first_batches`` over the consumed batches; a
checkpoint any part of which cannot be read or restored stops the run with a ``CheckpointError`` naming the file
(on every process), since going on without it would not be the exact resume this loop promises.
At the end: the EMA weights are exported as a ``VegaPipeline`` folder with a model card (:mod:`vega_hf.training.export`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from .checkpointing import (CheckpointError, TrainState, check_readable, check_rng_restored, checkpoint_dir,
                            list_checkpoints, read_rng_state, reading, resolve_resume)
from .components import build_model, build_optimizer, build_scheduler, build_tokenizer, build_vae
from .ema import EMA
from .lora import apply_lora, count_parameters
from .config import TrainConfig
from .data import (EpochSampler, VegaTrainingItems, build_packed, collate_items, frame_window, load_rows,
                   oversample_repeats, precompute_latents, sample_generator)

logger = logging.getLogger(__name__)
LOSS_TERMS = ("loss", "action_loss", "image_loss")


@dataclass
class TrainResult:
    state: TrainState
    stopped_early: bool
    history: list[dict] = field(default_factory=list)  # the logged rows (main process)
    export_dir: str | None = None
    seconds: float = 0.0


def make_accelerator(cfg: TrainConfig):
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    kwargs = {"step_scheduler_with_optimizer": False,  # the schedule counts optimiser steps, whatever the world size
              # lm_head never gets a gradient (no text loss) and a pack may hold no token of an expert.
              "kwargs_handlers": [DistributedDataParallelKwargs(find_unused_parameters=True)]}
    if cfg.training.mixed_precision is not None:
        kwargs["mixed_precision"] = cfg.training.mixed_precision
    return Accelerator(**kwargs)


class TrainingRun:
    """State of one run; :meth:`run` trains to ``training.max_steps`` (or until ``should_stop``)."""

    def __init__(self, cfg: TrainConfig, accelerator=None):
        self.cfg = cfg
        self.acc = accelerator or make_accelerator(cfg)
        if self.acc.distributed_type.name == "DEEPSPEED" and cfg.training.gradient_accumulation_steps != 1:
            raise ValueError("training.gradient_accumulation_steps must be 1 under DeepSpeed (its engine steps on "
                             "every backward); raise training.batch_size or the ds gradient_accumulation_steps")
        self.out = Path(cfg.training.output_dir)
        model = build_model(cfg)
        self.config = model.config
        self.tokenizer = build_tokenizer(cfg, self.config)
        self.vae = build_vae(cfg).to(self.acc.device)
        self.window = frame_window(self.config)
        if cfg.lora.enabled:
            model = apply_lora(model, cfg.lora)
        self.param_counts = count_parameters(model)
        with self.acc.main_process_first():
            rows = load_rows(cfg.data)
            if cfg.data.precompute_latents:
                rows = precompute_latents(rows, self.config, self.vae, self.window)
        self.num_examples = len(rows)
        items = VegaTrainingItems(rows, self.config, self.window)
        repeats = oversample_repeats(rows, cfg.data.oversample)
        self.sampler = EpochSampler(len(items), cfg.training.seed, repeats)
        loader = torch.utils.data.DataLoader(items, batch_size=cfg.training.batch_size, sampler=self.sampler,
                                             collate_fn=collate_items, drop_last=True)
        optimizer = build_optimizer(model.parameters(), cfg.optim)
        scheduler = build_scheduler(optimizer, cfg.schedule, cfg.training.max_steps)
        self.model, self.optimizer, self.loader, self.scheduler = self.acc.prepare(model, optimizer, loader, scheduler)
        if len(self.loader) == 0:
            raise ValueError(f"data: {self.num_examples} examples give no full global batch of "
                             f"{cfg.training.batch_size} x {self.acc.num_processes} processes")
        self.ema = EMA(self._named_params(), cfg.ema.decay, cfg.ema.update_every) if cfg.ema.enabled else None
        self.state = TrainState()
        self.history: list[dict] = []

    # ------------------------------------------------------------------------------------------ helpers
    @property
    def sharded(self) -> bool:
        return self.acc.distributed_type.name in ("FSDP", "DEEPSPEED")

    def _named_params(self):
        return list(self.acc.unwrap_model(self.model).named_parameters())

    def _ema_file(self, folder: Path) -> Path:
        # Sharded runs keep the EMA of each process's shard; replicated runs one copy.
        return folder / (f"ema_{self.acc.process_index}.safetensors" if self.sharded else "ema.safetensors")

    def _log(self, row: dict) -> None:
        if not self.acc.is_main_process:
            return
        self.history.append(row)
        self.out.mkdir(parents=True, exist_ok=True)
        with open(self.out / "train_log.jsonl", "a", encoding="utf-8") as f:
            f.write(json.dumps(row) + "\n")

    # --------------------------------------------------------------------------------------- checkpoints
    def save_checkpoint(self) -> Path:
        folder = checkpoint_dir(self.out, self.state.step)
        self.acc.wait_for_everyone()
        self.acc.save_state(str(folder))
        if self.ema is not None and (self.sharded or self.acc.is_main_process):
            self.ema.save(self._ema_file(folder))
        self.acc.wait_for_everyone()
        if self.acc.is_main_process:
            self.state.save(folder / "train_state.json")  # last: marks the checkpoint complete
            for old in list_checkpoints(self.out)[:-self.cfg.training.keep_checkpoints]:
                shutil.rmtree(old, ignore_errors=True)
        self.acc.wait_for_everyone()
        return folder

    def load_checkpoint(self, folder: Path) -> None:
        """Restore every part of a checkpoint, or raise :class:`CheckpointError` naming the one that cannot be
        read. Everything is checked before anything is restored, and every process stops together."""
        folder = Path(folder)
        state, rng = self._on_every_process(self._read_checkpoint, folder)
        self._on_every_process(self._restore_checkpoint, folder, rng)
        self.state = state
        logger.info("resumed from %s at step %d", folder, self.state.step)

    def _read_checkpoint(self, folder: Path) -> tuple[TrainState, dict]:
        """The training position and RNG states, after checking that the files ``load_state`` and the EMA will
        read can be parsed (so a broken one is named, and nothing is half-restored)."""
        from accelerate.utils import MODEL_NAME, OPTIMIZER_NAME, SAFE_MODEL_NAME, SCALER_NAME, SCHEDULER_NAME

        state_file = folder / "train_state.json"
        state = TrainState.load(state_file)
        if state.batch_in_epoch > len(self.loader):
            raise CheckpointError(f"{state_file}: batch_in_epoch {state.batch_in_epoch} is past the end of an epoch "
                                  f"of {len(self.loader)} batches, so the data position cannot be resumed (the data "
                                  "or training.batch_size changed since this checkpoint); start over with "
                                  "training.resume=none")
        rng = read_rng_state(self._rng_file(folder))
        files = {}
        if not self.sharded:  # FSDP and DeepSpeed keep weights and optimiser in layouts of their own
            model = folder / f"{SAFE_MODEL_NAME}.safetensors"
            legacy = folder / f"{MODEL_NAME}.bin"  # load_state's fallback when there is no safetensors file
            files[legacy if not model.exists() and legacy.exists() else model] = "model weights"
            files[folder / f"{OPTIMIZER_NAME}.bin"] = "optimiser state"
        if self.acc.distributed_type.name != "DEEPSPEED":  # the DeepSpeed engine saves its own schedule
            files[folder / f"{SCHEDULER_NAME}.bin"] = "learning-rate schedule state"
        if self.acc.scaler is not None:
            files[folder / SCALER_NAME] = "fp16 gradient scaler state"
        if self.ema is not None:
            files[self._ema_file(folder)] = "EMA weights"
        for path, what in files.items():
            check_readable(path, what)
        return state, rng

    def _restore_checkpoint(self, folder: Path, rng: dict) -> None:
        try:
            self.acc.load_state(str(folder))
        except Exception as err:  # a part that parsed but does not fit (e.g. other shapes), or a sharded layout
            raise CheckpointError(f"{folder}: accelerate's load_state failed ({type(err).__name__}: "
                                  f"{str(err).strip()[:300]})") from err
        check_rng_restored(self._rng_file(folder), rng)
        if self.ema is not None:
            with reading(self._ema_file(folder), "EMA weights"):
                self.ema.load(self._ema_file(folder))

    def _rng_file(self, folder: Path) -> Path:
        from accelerate.utils import RNG_STATE_NAME

        return folder / f"{RNG_STATE_NAME}_{self.acc.process_index}.pkl"

    def _on_every_process(self, fn, folder: Path, *args):
        """``fn(folder, *args)``; when it raises :class:`CheckpointError` on any process it raises on all of them
        (a process that went on alone would wait forever in the first collective)."""
        result, error = None, None
        try:
            result = fn(folder, *args)
        except CheckpointError as err:
            error = err
        failed = int(self.acc.reduce(torch.tensor([float(error is not None)], device=self.acc.device), "sum").item())
        if error is not None:
            raise error
        if failed:
            raise CheckpointError(f"{folder}: {failed} other process(es) could not resume from this checkpoint "
                                  "(their errors name the files)")
        return result

    # --------------------------------------------------------------------------------------------- steps
    def train_step(self, batch: list[dict]) -> dict:
        """One optimiser step on this process's ``batch``; returns this process's loss terms (floats)."""
        cfg, step = self.cfg, self.state.step
        b, pack = cfg.training.batch_size, cfg.training.pack_size
        groups = [batch[i:i + pack] for i in range(0, len(batch), pack)]
        terms = dict.fromkeys(LOSS_TERMS, 0.0)
        for j, group in enumerate(groups):
            first = self.acc.process_index * b + j * pack  # position in the global batch
            gens = [sample_generator(cfg.training.seed, step, first + i, stream=1) for i in range(len(group))]
            packed = build_packed(group, self.config, self.tokenizer, self.window, gens, self.vae, cfg.data.vae_sample)
            noise = sample_generator(cfg.training.seed, step, first, stream=2)
            sync = j == len(groups) - 1
            with contextlib.nullcontext() if sync else self.acc.no_sync(self.model):
                out = self.model(packed, generator=noise)  # prepare() wrapped forward in the launcher's autocast
                weight = len(group) / b
                self.acc.backward(out.loss * weight)
            for name in LOSS_TERMS:
                value = getattr(out, name)
                terms[name] += weight * (float(value.detach()) if value is not None else math.nan)
        grad_norm = self.acc.clip_grad_norm_(self.model.parameters(), cfg.optim.max_grad_norm)
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        terms["grad_norm"] = float(grad_norm) if grad_norm is not None else math.nan
        return terms

    def _reduce(self, terms: dict) -> dict:
        values = torch.tensor([terms[k] for k in (*LOSS_TERMS, "grad_norm")], dtype=torch.float64,
                              device=self.acc.device)
        values = self.acc.reduce(values, reduction="mean")
        return dict(zip((*LOSS_TERMS, "grad_norm"), values.tolist()))

    # ----------------------------------------------------------------------------------------------- run
    def run(self, should_stop=None) -> TrainResult:
        """Train until ``training.max_steps``. ``should_stop(state) -> bool`` is asked after every step (tests
        use it to interrupt a run); an interrupted run neither checkpoints nor exports.

        Progress, on the main process: one bar in optimiser steps on a terminal, with log lines (resume,
        checkpoints) printed above it rather than through it; elsewhere (a log file, a pipe) no bar but one
        INFO line per logged row (``training.log_every``)."""
        from tqdm.auto import tqdm
        from tqdm.contrib.logging import logging_redirect_tqdm

        cfg = self.cfg.training
        with logging_redirect_tqdm():
            resume = resolve_resume(cfg.resume, self.out)
            if resume is not None:
                self.load_checkpoint(resume)
            if self.acc.is_main_process:
                self.out.mkdir(parents=True, exist_ok=True)
                from ..utils.io import write_json_atomic

                write_json_atomic(self.out / "config.json", self.cfg.to_dict())
            # disable=None: tqdm draws only when stderr is a terminal (no carriage returns in a log file).
            bar = tqdm(total=cfg.max_steps, initial=self.state.step, desc="train", unit="step",
                       disable=None if self.acc.is_main_process else True)
            start = time.perf_counter()
            try:
                stopped = self._steps(bar, should_stop, start)
            finally:
                bar.close()
        result = TrainResult(self.state, stopped, self.history, seconds=time.perf_counter() - start)
        if not stopped and self.cfg.export.enabled:
            from .export import export_run

            result.export_dir = export_run(self, result)
        self.acc.wait_for_everyone()
        return result

    def _steps(self, bar, should_stop, start: float) -> bool:
        """The epoch loop of :meth:`run`; returns whether ``should_stop`` interrupted it."""
        cfg = self.cfg.training
        global_batch = cfg.batch_size * self.acc.num_processes
        while self.state.step < cfg.max_steps:
            skip = self.state.batch_in_epoch
            loader = self.acc.skip_first_batches(self.loader, skip) if skip else self.loader
            # accelerate's loaders call set_epoch(own iteration count) when iterated, and a skipping loader
            # starts counting at 0: pin both to the run's epoch so the permutation is the epoch's.
            loader.set_epoch(self.state.epoch)
            self.sampler.set_epoch(self.state.epoch)
            for batch in loader:
                terms = self.train_step(batch)
                s = self.state
                s.step, s.batch_in_epoch, s.samples_seen = s.step + 1, s.batch_in_epoch + 1, s.samples_seen + global_batch
                if self.ema is not None:
                    self.ema.step(self._named_params(), s.step)
                if s.step % cfg.log_every == 0 or s.step == cfg.max_steps:
                    row = {"step": s.step, **self._reduce(terms), "lr": self.scheduler.get_last_lr()[0],
                           "epoch": s.epoch, "samples": s.samples_seen,
                           "seconds": round(time.perf_counter() - start, 2)}
                    self._log(row)
                    self._report(bar, row)
                bar.update()
                if s.step % cfg.checkpoint_every == 0 or s.step == cfg.max_steps:
                    self.save_checkpoint()
                if should_stop is not None and should_stop(s):
                    return True
                if s.step >= cfg.max_steps:
                    return False
            self.state.epoch, self.state.batch_in_epoch = self.state.epoch + 1, 0
        return False

    def _report(self, bar, row: dict) -> None:
        """A logged row on the bar (a terminal) or as one INFO line (a log file: the bar is off there)."""
        if not self.acc.is_main_process:
            return
        if not bar.disable:
            bar.set_postfix(loss=f"{row['loss']:.4f}")
        else:
            logger.info("train: step %d/%d, loss %.4f, lr %.3g, %.1f s", row["step"], self.cfg.training.max_steps,
                        row["loss"], row["lr"], row["seconds"])


def train(cfg: TrainConfig, should_stop=None, accelerator=None) -> TrainResult:
    """Build a :class:`TrainingRun` from ``cfg`` and run it."""
    return TrainingRun(cfg, accelerator).run(should_stop)
