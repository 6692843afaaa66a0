"""End of a run: the EMA weights as a ``VegaPipeline`` folder (model, vae, scheduler, tokenizer), the LoRA
adapter when there is one, ``run_info.json`` and a model card generated from the run.

Every folder is written next to its destination under a temporary name and moved into place
(:func:`vega_hf.utils.io.atomic_dir`), so an interrupted export never leaves a half-written pipeline.
:func:`push_run` uploads such a folder, card and run_info included, to the Hub.
"""

from __future__ import annotations

import copy
import os
import platform
from pathlib import Path

import torch

from ..pipelines.vega.input_checks import PAPER_SAMPLING
from ..utils.io import atomic_dir, atomic_write_text, write_json_atomic
from .cards import render_model_card


def hardware_summary(accelerator) -> dict:
    """Where the run ran: device names, process count, mixed precision, CPU threads."""
    if torch.cuda.is_available():
        device = torch.cuda.get_device_name(accelerator.device)
    else:
        device = f"CPU ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"
    return {"device": device, "num_processes": accelerator.num_processes,
            "distributed_type": accelerator.distributed_type.name, "mixed_precision": accelerator.mixed_precision,
            "torch_threads": torch.get_num_threads(), "torch": torch.__version__}


def ema_model_copy(trainer):
    """A CPU copy of the trained model holding the EMA weights (LoRA: still a PeftModel)."""
    acc = trainer.acc
    unwrapped = acc.unwrap_model(trainer.model)
    if not trainer.sharded:
        copied = copy.deepcopy(unwrapped).cpu()  # keeps the training dtype; the EMA is cast into it
        if trainer.ema is not None:
            trainer.ema.copy_to(copied.named_parameters())
        return copied
    # Sharded (FSDP / ZeRO): put the EMA shards in place, gather a full state dict, rebuild on the CPU.
    swap = trainer.ema.swapped_into(unwrapped.named_parameters()) if trainer.ema is not None else _null()
    with swap:
        state_dict = acc.get_state_dict(trainer.model)
    if not acc.is_main_process:
        return None
    from ..models.vega.modeling_vega import VegaModel
    from .lora import apply_lora

    model = VegaModel(copy.deepcopy(trainer.config))
    if trainer.cfg.lora.enabled:
        model = apply_lora(model, trainer.cfg.lora)
    model.load_state_dict(state_dict)
    return model


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def export_run(trainer, result) -> str | None:
    """Write the pipeline folder, run_info.json and the model card; returns the pipeline folder (main
    process) or None (other processes)."""
    from diffusers import FlowMatchEulerDiscreteScheduler

    from ..pipelines.vega.pipeline_vega import VegaPipeline

    cfg, acc = trainer.cfg, trainer.acc
    acc.wait_for_everyone()
    model = ema_model_copy(trainer)
    if not acc.is_main_process:
        return None
    dest = Path(cfg.export.dir or Path(cfg.training.output_dir) / "pipeline")
    with atomic_dir(dest) as tmp:
        if cfg.lora.enabled:
            model.save_pretrained(str(tmp / "lora_adapter"))  # adapter_model.safetensors + adapter_config.json
            model = model.merge_and_unload()
        model.eval()
        scheduler = FlowMatchEulerDiscreteScheduler(shift=cfg.export.scheduler_shift)
        pipe = VegaPipeline(model=model, vae=copy.deepcopy(trainer.vae).cpu(), scheduler=scheduler,
                            tokenizer=trainer.tokenizer, sampling=cfg.export.sampling)
        pipe.save_pretrained(str(tmp))
        info = run_info(trainer, result)
        write_json_atomic(tmp / "run_info.json", info)
        card = render_model_card(info)
        atomic_write_text(tmp / "README.md", card)
    if cfg.export.model_card:
        atomic_write_text(cfg.export.model_card, card)
    return str(dest)


def push_run(folder, repo_id: str, *, token: str | None = None, private: bool | None = None,
             commit_message: str | None = None, create_pr: bool = False):
    """Upload an exported run folder (pipeline, ``lora_adapter/``, ``run_info.json``, its card ``README.md``)
    to the Hub repo ``repo_id``; returns the ``CommitInfo``.

    The card is checked with the Hub library first (:func:`vega_hf.utils.hub.check_card`), so a folder with a
    missing or broken card is refused before anything is uploaded."""
    from ..utils.hub import check_card, upload_folder

    folder = Path(folder)
    for name in ("model_index.json", "run_info.json", "README.md"):
        if not (folder / name).is_file():
            raise ValueError(f"folder: {folder} is not an exported run (no {name})")
    check_card(folder / "README.md")
    return upload_folder(folder, repo_id, token=token, private=private, create_pr=create_pr,
                         commit_message=commit_message or f"Upload vega-hf run {folder.name}")


def run_info(trainer, result) -> dict:
    """Everything the model card says about the run, as JSON."""
    cfg, state = trainer.cfg, result.state
    last = result.history[-1] if result.history else {}
    tail = result.history[-10:]
    mean_tail = {k: sum(r[k] for r in tail) / len(tail) for k in ("loss", "action_loss", "image_loss")
                 if tail and all(isinstance(r.get(k), float) and r[k] == r[k] for r in tail)}
    mc = trainer.config
    return {
        "name": cfg.export.name,
        "recipe": cfg.source,
        "config": cfg.to_dict(),
        "model": {"parameters": trainer.param_counts, "experts": list(mc.expert_names),
                  "widths": {e: mc.expert_config(e).hidden_size for e in mc.expert_names},
                  "layers": mc.num_hidden_layers, "planner_expert": mc.planner_expert, "world_model": mc.world_model,
                  "history_actions": mc.history_actions, "action_prior": mc.action_prior,
                  "action_dx_knee": mc.action_dx_knee,
                  "vae_image": mc.vae_image_max_size,
                  "vit_image": mc.vit_image_max_size, "vocab_size": len(trainer.tokenizer)},
        "data": {"source": cfg.data.source, "split": cfg.data.split, "sim_config": cfg.data.sim_config,
                 "path": cfg.data.path, "examples": trainer.num_examples},
        "training": {"steps": state.step, "epochs": state.epoch + state.batch_in_epoch / max(1, len(trainer.loader)),
                     "samples_seen": state.samples_seen,
                     "global_batch": cfg.training.batch_size * trainer.acc.num_processes,
                     "seconds": round(result.seconds, 1), "final_log": last, "mean_last_10": mean_tail},
        "hardware": hardware_summary(trainer.acc),
        "sampling": {**PAPER_SAMPLING, **cfg.export.sampling},
        "notes": cfg.export.notes,
    }
