"""Exponential moving average of the trainable weights (the exported model is the EMA).

Why hand-written and not diffusers' ``diffusers.training_utils.EMAModel``: under DeepSpeed ZeRO-3 (and FSDP)
each process holds only a shard of every parameter, and the EMA should stay sharded too. Here the shadows are
float32 copies of exactly this process's part (``ds_tensor`` under ZeRO-3, the local shard view under FSDP), so
an update is local arithmetic and never gathers a full parameter. ``EMAModel.step`` instead wraps the
parameters in ``deepspeed.zero.GatheredParameters`` under ZeRO-3, i.e. all-gathers every full parameter at every
optimiser step (for the 7B model, the whole model's worth of communication per step), and clones its shadows in
the parameters' own dtype (bf16 weights would give bf16 shadows, which drop updates of ``(1 - decay) * delta``
smaller than bf16's resolution at decay 0.9999). Only the export gathers, once (:meth:`EMA.swapped_into`).
"""

from __future__ import annotations

import torch

from ..utils.io import atomic_write_file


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
        atomic_write_file(path, lambda tmp: save_file({n: s.contiguous() for n, s in self.shadow.items()}, tmp, metadata=meta))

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
