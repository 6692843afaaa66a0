"""Reusable pieces of the fine-tuning recipe (``recipes/finetune.py``): components, optimiser and schedule,
EMA, LoRA and resume state. The loop itself is :mod:`vega_hf.training_loop`; data in
:mod:`vega_hf.training_data`; the YAML schema in :mod:`vega_hf.training_config`.

Defaults follow architecture.md §7: AdamW (lr 2e-5, betas (0.9, 0.95), eps 1e-15, no weight decay), gradient
clipping at 1.0, 2500 linear warm-up steps then a constant rate, an EMA of the weights with decay 0.9999 (the
exported model is the EMA), a frozen VAE, everything else trainable (or LoRA adapters on chosen experts).
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from .configuration_vega import VegaConfig
from .modeling_vega import VegaModel
from .training_config import LoraSection, OptimSection, ScheduleSection, TrainConfig, require_resolved

# ------------------------------------------------------------------------------------------- components


def _pipeline_part(path: str | None, part: str) -> str | None:
    """``path/part`` when ``path`` is a VegaPipeline folder (has model_index.json), else ``path``."""
    if path is None:
        return None
    return os.path.join(path, part) if os.path.isfile(os.path.join(path, "model_index.json")) else path


def build_model(cfg: TrainConfig) -> VegaModel:
    """The model to train: ``model.pretrained`` (a VegaModel or VegaPipeline folder) or a fresh
    ``VegaConfig.<preset>(**model.config)`` initialised from ``training.seed``."""
    m = cfg.model
    if m.pretrained is not None:
        require_resolved("model.pretrained", m.pretrained)
        model = VegaModel.from_pretrained(_pipeline_part(m.pretrained, "model"),
                                          attn_implementation=m.attn_implementation, **m.config)
    else:
        config = getattr(VegaConfig, m.preset)(**m.config)
        config._attn_implementation = m.attn_implementation
        with torch.random.fork_rng():
            torch.manual_seed(cfg.training.seed)
            model = VegaModel(config)
    if m.activation_checkpointing:
        model.activation_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    return model.train()


def build_tokenizer(cfg: TrainConfig, config: VegaConfig):
    """The tokenizer (``tokenizer.path``, the pretrained pipeline's, or the offline BPE for smoke runs),
    checked against the model config's special-token ids."""
    from .processing_vega import check_tokenizer

    t = cfg.tokenizer
    if t.offline_vocab_size is not None:
        from .tokenization import offline_tokenizer

        tok = offline_tokenizer(t.offline_vocab_size)
    else:
        path = t.path or _pipeline_part(cfg.model.pretrained, "tokenizer")
        if path is None:
            raise ValueError("tokenizer: give tokenizer.path, tokenizer.offline_vocab_size or a model.pretrained "
                             "pipeline folder")
        from transformers import AutoTokenizer

        tok = AutoTokenizer.from_pretrained(require_resolved("tokenizer.path", path))
    check_tokenizer(config, tok)
    return tok


def build_vae(cfg: TrainConfig):
    """The frozen diffusers ``AutoencoderKL`` (eval mode, no gradients)."""
    from diffusers import AutoencoderKL

    v = cfg.vae
    if v.random is not None:
        with torch.random.fork_rng():
            torch.manual_seed(cfg.training.seed)
            vae = AutoencoderKL(**v.random)
    else:
        path = v.path or _pipeline_part(cfg.model.pretrained, "vae")
        if path is None:
            raise ValueError("vae: give vae.path, vae.random or a model.pretrained pipeline folder")
        vae = AutoencoderKL.from_pretrained(require_resolved("vae.path", path), subfolder=v.subfolder)
    return vae.eval().requires_grad_(False)


def build_optimizer(parameters, optim: OptimSection) -> torch.optim.Optimizer:
    """AdamW over the trainable parameters (architecture.md §7 defaults)."""
    params = [p for p in parameters if p.requires_grad]
    if not params:
        raise ValueError("build_optimizer: the model has no trainable parameters")
    return torch.optim.AdamW(params, lr=optim.lr, betas=optim.betas, eps=optim.eps, weight_decay=optim.weight_decay)


def build_scheduler(optimizer, schedule: ScheduleSection, max_steps: int):
    """transformers' schedule: linear warm-up, then constant (paper), cosine or linear decay."""
    from transformers import get_scheduler

    return get_scheduler(schedule.name, optimizer, num_warmup_steps=schedule.warmup_steps,
                         num_training_steps=max_steps)


# ------------------------------------------------------------------------------------------------- EMA


class EMA:
    """Exponential moving average of the trainable parameters: ``shadow <- decay * shadow + (1 - decay) * p``
    after every ``update_every``-th optimiser step (fixed decay, as in the paper; shadows kept in float32).

    Under FSDP the parameters are this process's shards and so are the shadows; :meth:`swapped_into` puts the
    shadows into the live parameters so a full state dict can be gathered (export).
    """

    def __init__(self, named_parameters, decay: float = 0.9999, update_every: int = 1):
        self.decay, self.update_every = float(decay), int(update_every)
        self.shadow = {n: _local(p).detach().float().clone() for n, p in named_parameters if p.requires_grad}
        self.num_updates = 0

    def _live(self, named_parameters) -> list[torch.Tensor]:
        params = dict(named_parameters)
        missing = [n for n in self.shadow if n not in params]
        if missing:
            raise ValueError(f"EMA: parameters {missing[:3]} ... are not in the model")
        return [_local(params[n]) for n in self.shadow]

    @torch.no_grad()
    def step(self, named_parameters, global_step: int) -> None:
        """Update after optimiser step ``global_step`` (1-based) when it is a multiple of ``update_every``."""
        if global_step % self.update_every:
            return
        live = [p.detach().float() for p in self._live(named_parameters)]
        torch._foreach_lerp_(list(self.shadow.values()), live, 1.0 - self.decay)
        self.num_updates += 1

    @torch.no_grad()
    def copy_to(self, named_parameters) -> None:
        for p, s in zip(self._live(named_parameters), self.shadow.values()):
            p.copy_(s.to(p.dtype))

    class _Swap:
        def __init__(self, ema, named_parameters):
            self.ema, self.params = ema, ema._live(named_parameters)

        def __enter__(self):
            self.saved = [p.detach().clone() for p in self.params]
            self.ema.copy_to(zip(self.ema.shadow, self.params))
            return self

        def __exit__(self, *exc):
            with torch.no_grad():
                for p, s in zip(self.params, self.saved):
                    p.copy_(s)

    def swapped_into(self, named_parameters) -> "EMA._Swap":
        """Context manager: the model holds the EMA weights inside, its own weights again after."""
        return EMA._Swap(self, list(named_parameters))

    def save(self, path) -> None:
        """``ema.safetensors`` (shadows + decay / update count in the metadata), written atomically."""
        from safetensors.torch import save_file

        meta = {"decay": repr(self.decay), "update_every": str(self.update_every), "num_updates": str(self.num_updates)}
        _atomic(path, lambda tmp: save_file({n: s.contiguous() for n, s in self.shadow.items()}, tmp, metadata=meta))

    def load(self, path) -> None:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            names = set(f.keys())
            if names != set(self.shadow):
                raise ValueError(f"EMA file {str(path)!r} holds other parameters than the model's trainable ones")
            for n in self.shadow:
                self.shadow[n].copy_(f.get_tensor(n))
        self.num_updates = int(meta.get("num_updates", 0))


def _local(p: torch.Tensor) -> torch.Tensor:
    """The part of a parameter this process holds: DeepSpeed ZeRO-3 keeps it in ``ds_tensor``; FSDP's
    use_orig_params views and DDP replicas are the parameter itself."""
    return getattr(p, "ds_tensor", p)


def _atomic(path, write) -> None:
    """Run ``write(tmp_path)`` then move the temporary file onto ``path`` (same directory)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json_atomic(path, data) -> None:
    def write(tmp):
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=2, sort_keys=True)
            f.write("\n")
    _atomic(path, write)


# ------------------------------------------------------------------------------------------------ LoRA


def lora_target_regex(experts, modules) -> str:
    """A full-match regex for peft's ``target_modules``: the named projections of the named experts only.

    Module names are ``layers.N.experts.<expert>.<q|k|v|o>_proj`` and ``...experts.<expert>.mlp.<gate|up|down>_proj``;
    a plain ``"q_proj"`` would match every expert's (peft matches names exactly or as a dotted suffix).
    """
    attn = [m for m in modules if m in ("q_proj", "k_proj", "v_proj", "o_proj")]
    mlp = [f"mlp\\.{m}" for m in modules if m in ("gate_proj", "up_proj", "down_proj")]
    return rf"(.*\.)?layers\.\d+\.experts\.({'|'.join(experts)})\.({'|'.join(attn + mlp)})"


def apply_lora(model: VegaModel, lora: LoraSection):
    """Wrap ``model`` in a peft ``PeftModel``: LoRA adapters on ``lora.modules`` of ``lora.experts``; every
    other weight frozen except ``lora.modules_to_save``. Returns the PeftModel."""
    from peft import LoraConfig, get_peft_model

    missing = [e for e in lora.experts if e not in model.config.expert_names]
    if missing:
        raise ValueError(f"lora.experts: the model has experts {list(model.config.expert_names)}, not {missing}")
    config = LoraConfig(r=lora.r, lora_alpha=lora.alpha, lora_dropout=lora.dropout,
                        target_modules=lora_target_regex(lora.experts, lora.modules),
                        modules_to_save=list(lora.modules_to_save) or None)
    return get_peft_model(model, config)


def count_parameters(model) -> dict[str, int]:
    """{"trainable": n, "total": n} parameter counts."""
    total = sum(p.numel() for p in model.parameters())
    return {"trainable": sum(p.numel() for p in model.parameters() if p.requires_grad), "total": total}


# ------------------------------------------------------------------------------------------ resume state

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
