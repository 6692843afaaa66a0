"""The components a training run builds from its config: model, tokenizer, VAE, optimiser and schedule.

The loop itself is :mod:`vega_hf.training.loop`; data in :mod:`vega_hf.training.data`; the YAML schema in
:mod:`vega_hf.training.config`; EMA, LoRA and resume state in :mod:`~vega_hf.training.ema`,
:mod:`~vega_hf.training.lora` and :mod:`~vega_hf.training.checkpointing`.

Defaults follow architecture.md §7: AdamW (lr 2e-5, betas (0.9, 0.95), eps 1e-15, no weight decay), gradient
clipping at 1.0, 2500 linear warm-up steps then a constant rate, an EMA of the weights with decay 0.9999 (the
exported model is the EMA), a frozen VAE, everything else trainable (or LoRA adapters on chosen experts).
"""

from __future__ import annotations

import os

import torch

from ..models.vega.configuration_vega import VegaConfig
from ..models.vega.modeling_vega import VegaModel
from .config import OptimSection, ScheduleSection, TrainConfig, require_resolved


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
    from ..models.vega.tokenization import check_tokenizer

    t = cfg.tokenizer
    if t.offline_vocab_size is not None:
        from ..models.vega.tokenization import offline_tokenizer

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
