"""FLUX autoencoder: BFL ``ae.safetensors`` -> a diffusers ``AutoencoderKL`` folder (own key mapping, offline).

BFL layout (the FLUX.1 reference code): ``encoder.down.{i}.block.{j}`` residual blocks (``norm1``, ``conv1``,
``norm2``, ``conv2``, ``nin_shortcut`` when the width changes), ``encoder.down.{i}.downsample.conv`` on every
level but the last, ``{encoder,decoder}.mid.{block_1,attn_1,block_2}`` with the attention's ``norm``, ``q``,
``k``, ``v``, ``proj_out`` as 1x1 convolutions, ``norm_out`` / ``conv_in`` / ``conv_out``; the decoder's
``decoder.up.{i}`` is indexed by resolution level (0 = full resolution), each with ``layers_per_block + 1``
blocks and an ``upsample.conv`` on every level but 0.

diffusers names the same weights ``down_blocks.{i}.resnets.{j}`` (``conv_shortcut``), ``downsamplers.0``,
``mid_block.resnets.{0,1}`` / ``mid_block.attentions.0`` (``group_norm``, ``to_q``, ``to_k``, ``to_v``,
``to_out.0`` as Linear), ``conv_norm_out``, and numbers the decoder's ``up_blocks`` from the lowest
resolution: ``up_blocks.k`` = BFL ``up.{levels - 1 - k}``. Both use GroupNorm(32, eps 1e-6), SiLU, nearest
2x upsampling, an asymmetric (0, 1, 0, 1) pad before the stride-2 downsampling conv, one attention head over
all pixels, no quant convs, and an encoder that outputs (mean, logvar) with 2 x latent channels.

Scale / shift are not stored in ``ae.safetensors``: FLUX uses scale 0.3611, shift 0.1159
(latent = scale * (z - shift)), written to the diffusers config.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch

from .checkpoint import SafetensorsReader, ShardedWriter, check_finite

FLUX_SCALING_FACTOR = 0.3611
FLUX_SHIFT_FACTOR = 0.1159
FLUX_NORM_GROUPS = 32  # the BFL code hard-codes GroupNorm(32, ...)

_RESNET_PARTS = {"norm1": "norm1", "conv1": "conv1", "norm2": "norm2", "conv2": "conv2",
                 "nin_shortcut": "conv_shortcut"}
_ATTN_PARTS = {"norm": "group_norm", "q": "to_q", "k": "to_k", "v": "to_v", "proj_out": "to_out.0"}
_OUTER = {"conv_in": "conv_in", "conv_out": "conv_out", "norm_out": "conv_norm_out"}


def _levels(shapes: dict[str, tuple[int, ...]], side: str, group: str) -> int:
    found = {int(m.group(1)) for k in shapes if (m := re.match(rf"{side}\.{group}\.(\d+)\.", k))}
    if not found or found != set(range(len(found))):
        raise ValueError(f"ae.safetensors: expected {side}.{group}.0 .. N blocks (BFL FLUX layout), "
                         f"found {sorted(found)}")
    return len(found)


def bfl_to_diffusers_key(name: str, levels: int) -> str | None:
    """The diffusers ``AutoencoderKL`` name of one BFL key (``None``: not part of the BFL layout)."""
    side, _, rest = name.partition(".")
    if side not in ("encoder", "decoder"):
        return None
    m = re.fullmatch(r"(conv_in|conv_out|norm_out)\.(weight|bias)", rest)
    if m:
        return f"{side}.{_OUTER[m.group(1)]}.{m.group(2)}"
    m = re.fullmatch(r"mid\.block_([12])\.(\w+)\.(weight|bias)", rest)
    if m and m.group(2) in _RESNET_PARTS:
        return f"{side}.mid_block.resnets.{int(m.group(1)) - 1}.{_RESNET_PARTS[m.group(2)]}.{m.group(3)}"
    m = re.fullmatch(r"mid\.attn_1\.(\w+)\.(weight|bias)", rest)
    if m and m.group(1) in _ATTN_PARTS:
        return f"{side}.mid_block.attentions.0.{_ATTN_PARTS[m.group(1)]}.{m.group(2)}"
    encoder = side == "encoder"
    group, blocks, sampler = ("down", "down_blocks", "downsample") if encoder else ("up", "up_blocks", "upsample")
    m = re.fullmatch(rf"{group}\.(\d+)\.block\.(\d+)\.(\w+)\.(weight|bias)", rest)
    if m and m.group(3) in _RESNET_PARTS:
        level = int(m.group(1)) if side == "encoder" else levels - 1 - int(m.group(1))
        return f"{side}.{blocks}.{level}.resnets.{m.group(2)}.{_RESNET_PARTS[m.group(3)]}.{m.group(4)}"
    m = re.fullmatch(rf"{group}\.(\d+)\.{sampler}\.conv\.(weight|bias)", rest)
    if m:
        level = int(m.group(1)) if side == "encoder" else levels - 1 - int(m.group(1))
        return f"{side}.{blocks}.{level}.{sampler}rs.0.conv.{m.group(2)}"
    return None


def bfl_vae_config(shapes: dict[str, tuple[int, ...]], scaling_factor: float = FLUX_SCALING_FACTOR,
                   shift_factor: float = FLUX_SHIFT_FACTOR, norm_num_groups: int = FLUX_NORM_GROUPS) -> dict:
    """The diffusers ``AutoencoderKL`` config of a BFL autoencoder, read from its tensor shapes."""
    for key in ("encoder.conv_in.weight", "decoder.conv_in.weight", "encoder.conv_out.weight",
                "decoder.conv_out.weight"):
        if key not in shapes:
            raise ValueError(f"ae.safetensors has no {key!r}: not a BFL FLUX autoencoder")
    levels = _levels(shapes, "encoder", "down")
    if _levels(shapes, "decoder", "up") != levels:
        raise ValueError("ae.safetensors: encoder and decoder have different numbers of levels")
    widths = [shapes[f"encoder.down.{i}.block.0.conv1.weight"][0] for i in range(levels)]
    layers = len({k.split(".")[4] for k in shapes if k.startswith("encoder.down.0.block.")})
    latent = shapes["decoder.conv_in.weight"][1]
    if shapes["encoder.conv_out.weight"][0] != 2 * latent:
        raise ValueError("ae.safetensors: encoder.conv_out must output 2 x latent channels (mean, logvar)")
    if any(w % norm_num_groups for w in widths):
        raise ValueError(f"block widths {widths} are not multiples of norm_num_groups={norm_num_groups}")
    return dict(in_channels=shapes["encoder.conv_in.weight"][1], out_channels=shapes["decoder.conv_out.weight"][0],
                down_block_types=["DownEncoderBlock2D"] * levels, up_block_types=["UpDecoderBlock2D"] * levels,
                block_out_channels=list(widths), layers_per_block=layers, act_fn="silu", latent_channels=latent,
                norm_num_groups=norm_num_groups, sample_size=1024, scaling_factor=scaling_factor,
                shift_factor=shift_factor, use_quant_conv=False, use_post_quant_conv=False,
                mid_block_add_attention=True, force_upcast=True)


def convert_flux_vae(src, out_dir, dtype: torch.dtype | None = None, allow_non_finite: bool = False,
                     **config_kwargs) -> dict:
    """Convert a BFL ``ae.safetensors`` into a diffusers ``AutoencoderKL`` folder at ``out_dir``.

    Every BFL tensor must map onto the diffusers model one-to-one with the expected shape (1x1 attention
    convs become Linear weights); anything else raises ``ValueError`` listing the keys. ``dtype``: output
    dtype (default: keep). NaN / infinite tensors are refused unless ``allow_non_finite``. Returns the
    diffusers config. Tensors are streamed (the VAE is written as one file).
    """
    from diffusers import AutoencoderKL

    out_dir = Path(out_dir)
    with SafetensorsReader.from_path(src) as reader:
        shapes = reader.shapes()
        config = bfl_vae_config(shapes, **config_kwargs)
        with torch.device("meta"):
            model = AutoencoderKL(**config)
        wanted = {k: tuple(v.shape) for k, v in model.state_dict().items()}
        levels = len(config["block_out_channels"])
        mapping, unexpected, mismatched = {}, [], []
        for name in sorted(shapes):
            target = bfl_to_diffusers_key(name, levels)
            if target is None or target not in wanted or target in mapping:
                unexpected.append(name)
                continue
            shape = shapes[name]
            if len(shape) == 4 and shape[2:] == (1, 1) and len(wanted[target]) == 2:
                shape = shape[:2]  # 1x1 conv of the attention -> Linear
            if shape != wanted[target]:
                mismatched.append(f"{name} {list(shapes[name])} -> {target} expects {list(wanted[target])}")
            mapping[target] = name
        missing = [k for k in wanted if k not in mapping]
        if unexpected or mismatched or missing:
            raise ValueError("ae.safetensors does not match the FLUX AutoencoderKL layout: "
                             f"unexpected {unexpected[:20]}, mis-shaped {mismatched[:20]}, missing {missing[:20]}")
        entries = [(k, wanted[k], dtype or reader.dtype(mapping[k])) for k in wanted]
        writer = ShardedWriter(out_dir, entries, max_shard_size="10GB", prefix="diffusion_pytorch_model")
        out_dir.mkdir(parents=True, exist_ok=True)
        for target, shape, out_dtype in entries:
            tensor = reader.get(mapping[target])
            check_finite(tensor, mapping[target], reader.file_of(mapping[target]).name, allow_non_finite)
            writer.add(target, tensor.reshape(shape).to(out_dtype))
            del tensor
        writer.close()
    model.save_config(out_dir)
    return config
