"""End of a run: the EMA weights as a ``VegaPipeline`` folder (model, vae, scheduler, tokenizer), the LoRA
adapter when there is one, ``run_info.json`` and a model card generated from the run.

Every folder is written next to its destination under a temporary name and moved into place, so an
interrupted export never leaves a half-written pipeline.
"""

from __future__ import annotations

import copy
import os
import platform
import shutil
import tempfile
from pathlib import Path

import torch

from ..pipelines.vega.input_checks import PAPER_SAMPLING
from ..utils.io import write_json_atomic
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


def replace_dir(tmp: Path, dest: Path) -> None:
    """Move the finished folder ``tmp`` onto ``dest`` (an older ``dest`` is removed only after that)."""
    old = None
    if dest.exists():
        old = dest.with_name(f".{dest.name}.old-{os.getpid()}")
        os.replace(dest, old)
    os.replace(tmp, dest)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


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
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=dest.parent))
    try:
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
        (tmp / "README.md").write_text(render_model_card(info), encoding="utf-8")
        replace_dir(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if cfg.export.model_card:
        card = Path(cfg.export.model_card)
        card.parent.mkdir(parents=True, exist_ok=True)
        card.write_text(render_model_card(info), encoding="utf-8")
    return str(dest)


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
