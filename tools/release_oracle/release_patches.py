"""Run-time patches that let the authors' Vega code (github zuosc19/Vega) run on a CPU in float32.

Nothing here edits or copies their files; every patch replaces a name in one of their modules after import:

* ``flash_attn``: a stand-in module whose ``flash_attn_varlen_func`` is written here with explicit boolean
  masks and ``torch.nn.functional.scaled_dot_product_attention``. Convention reproduced (flash-attn >= 2.1):
  packed (T, H, d) queries / keys / values split by ``cu_seqlens``; grouped-query attention (query head h reads
  key / value head ``h // (H_q / H_kv)``); ``causal=True`` aligns the mask to the BOTTOM-RIGHT corner, i.e.
  query i of a segment with Lq queries and Lk keys sees key j iff ``j <= i + Lk - Lq``; scale 1 / sqrt(d).
* float32 instead of bfloat16: their modules call ``x.to(torch.bfloat16)`` and enter ``torch.autocast`` in
  many places. Their module-global ``torch`` is replaced by :class:`Float32Torch`, a view of the real module
  whose ``bfloat16`` is ``torch.float32`` and whose ``autocast`` does nothing.
* ``sdpa_kernel``: their training attention forces the EFFICIENT_ATTENTION backend, which has no CPU kernel;
  replaced by a no-op context (the CPU math / flash kernels compute the same attention).
* torchvision: the PyPI wheel's C extension needs CUDA libraries; only its PIL resize path is used, so the
  two modules that register the (detection) C ops are stubbed before torchvision is imported.
* VAE posterior mean: :func:`posterior_mean` switches their ``DiagonalGaussian`` to return the mean.
"""

from __future__ import annotations

import contextlib
import importlib.machinery
import sys
import types

import torch
import torch.nn.functional as F


def flash_attn_varlen_func(q, k, v, cu_seqlens_q, cu_seqlens_k, max_seqlen_q=None, max_seqlen_k=None,
                           dropout_p=0.0, softmax_scale=None, causal=False, **unused):
    """CPU stand-in for flash-attn's varlen attention. q (Tq, Hq, d), k / v (Tk, Hkv, d) -> (Tq, Hq, d)."""
    if dropout_p:
        raise ValueError("the stand-in has no dropout")
    hq, hkv, d = q.shape[1], k.shape[1], q.shape[2]
    groups = hq // hkv
    out = q.new_empty(q.shape)
    cq, ck = cu_seqlens_q.tolist(), cu_seqlens_k.tolist()
    for s in range(len(cq) - 1):
        qs, ks, vs = q[cq[s]:cq[s + 1]], k[ck[s]:ck[s + 1]], v[ck[s]:ck[s + 1]]
        lq, lk = qs.shape[0], ks.shape[0]
        ks, vs = ks.repeat_interleave(groups, dim=1), vs.repeat_interleave(groups, dim=1)
        mask = None
        if causal:
            i = torch.arange(lq)[:, None]
            j = torch.arange(lk)[None, :]
            mask = j <= i + (lk - lq)  # bottom-right alignment
        o = F.scaled_dot_product_attention(qs.transpose(0, 1).float(), ks.transpose(0, 1).float(),
                                           vs.transpose(0, 1).float(), attn_mask=mask,
                                           scale=softmax_scale if softmax_scale is not None else d ** -0.5)
        out[cq[s]:cq[s + 1]] = o.transpose(0, 1).to(out.dtype)
    return out


class Float32Torch(types.ModuleType):
    """The real ``torch`` module, except ``bfloat16`` is float32 and ``autocast`` is a no-op."""

    bfloat16 = torch.float32

    def __init__(self):
        super().__init__("torch")

    def __getattr__(self, name):
        return getattr(torch, name)

    @staticmethod
    def autocast(*args, **kwargs):
        return contextlib.nullcontext()


def install_import_stubs() -> None:
    """Call before importing any of their modules (``flash_attn`` and torchvision's op registrations)."""
    fa = types.ModuleType("flash_attn")
    fa.__spec__ = importlib.machinery.ModuleSpec("flash_attn", None)  # transformers probes find_spec
    fa.flash_attn_varlen_func = flash_attn_varlen_func
    sys.modules["flash_attn"] = fa
    for name in ("torchvision._meta_registrations", "torchvision._autograd_registrations"):
        sys.modules.setdefault(name, types.ModuleType(name))


def force_float32(*modules) -> None:
    """Swap the module-global ``torch`` (and ``sdpa_kernel`` where present) of each of their modules."""
    proxy = Float32Torch()
    for mod in modules:
        if getattr(mod, "torch", None) is torch:
            mod.torch = proxy
        if hasattr(mod, "sdpa_kernel"):
            mod.sdpa_kernel = lambda *a, **k: contextlib.nullcontext()


def posterior_mean(vae) -> None:
    """Make their FLUX ``AutoEncoder.encode`` return the posterior mean (their default samples it)."""
    vae.reg.sample = False


def import_release(src: str):
    """Import their modules from the extracted release at ``src`` with every patch applied; returns a namespace
    with the modules used by the oracle."""
    install_import_stubs()
    if src not in sys.path:
        sys.path.insert(0, src)
    data_dir = f"{src}/data"  # their data modules import each other by bare name
    if data_dir not in sys.path:
        sys.path.insert(1, data_dir)
    names = ["modeling.bagel_action.qwen2_navit_action", "modeling.bagel_action.siglip_navit",
             "modeling.bagel_action.bagel_action", "modeling.autoencoder", "modeling.bagel_action",
             "inferencer", "data.transforms", "data.data_utils", "data.drive_dataset", "drive_dataset_backend",
             "trajectory", "modeling.qwen2"]
    mods = {n: importlib.import_module(n) for n in names}
    force_float32(mods["modeling.bagel_action.qwen2_navit_action"], mods["modeling.bagel_action.siglip_navit"],
                  mods["modeling.bagel_action.bagel_action"], mods["inferencer"])
    short = {n.split(".")[-1]: m for n, m in mods.items() if n != "modeling.bagel_action"}
    return types.SimpleNamespace(bagel_pkg=mods["modeling.bagel_action"], **short)
