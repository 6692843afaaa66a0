"""FLUX autoencoder: BFL ``ae.safetensors`` -> a diffusers ``AutoencoderKL`` folder, offline.

The BFL file is the LDM autoencoder layout (``encoder.down.{i}.block.{j}``, ``{encoder,decoder}.mid.{block_1,
attn_1,block_2}``, ``decoder.up.{i}`` indexed by resolution level, 1x1-conv attention), without a
``first_stage_model.`` prefix and without quant convs. diffusers' own single-file converter for LDM VAEs,
``diffusers.loaders.single_file_utils.convert_ldm_vae_checkpoint``, maps exactly that layout (checked: every
one of the 244 FLUX.1 names lands on the diffusers FLUX autoencoder with its shape), so the key names come
from it and no key map is kept here. ``AutoencoderKL.from_single_file(..., config=<local folder>,
local_files_only=True)`` loads the file offline too, but it reads the whole file into memory and reports a
missing tensor only as "Cannot copy out of meta tensor" and an extra one not at all; hence the converter is
run on names only (a placeholder per tensor: see :func:`diffusers_names`) and the tensors are then streamed,
checked one-to-one (unexpected / mis-shaped / missing listed by name) and checked finite.

Scale / shift are not stored in ``ae.safetensors``: FLUX uses scale 0.3611, shift 0.1159
(latent = scale * (z - shift)), written to the diffusers config.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import torch

from .checkpoint import SafetensorsReader, ShardedWriter, check_finite

FLUX_SCALING_FACTOR = 0.3611
FLUX_SHIFT_FACTOR = 0.1159
FLUX_NORM_GROUPS = 32  # the BFL code hard-codes GroupNorm(32, ...)


def _levels(shapes: dict[str, tuple[int, ...]], side: str, group: str) -> int:
    found = {int(m.group(1)) for k in shapes if (m := re.match(rf"{side}\.{group}\.(\d+)\.", k))}
    if not found or found != set(range(len(found))):
        raise ValueError(f"ae.safetensors: expected {side}.{group}.0 .. N blocks (BFL FLUX layout), "
                         f"found {sorted(found)}")
    return len(found)


def diffusers_names(shapes: dict[str, tuple[int, ...]], levels: int) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Run diffusers' LDM VAE converter on names only: diffusers name -> (BFL name, shape after the converter).

    Each BFL tensor is replaced by a one-element placeholder expanded to its shape and holding its index, so
    the converter's renames and 1x1-conv -> Linear slicing run without reading any data; a BFL name the
    converter drops does not appear. ``levels``: number of encoder (= decoder) blocks.
    """
    from diffusers.loaders.single_file_utils import convert_ldm_vae_checkpoint

    names = sorted(shapes)
    placeholders = {n: torch.full((1,) * len(shapes[n]), i, dtype=torch.int64).expand(shapes[n]) if shapes[n]
                    else torch.tensor(i) for i, n in enumerate(names)}
    blocks = {"down_block_types": ["DownEncoderBlock2D"] * levels, "up_block_types": ["UpDecoderBlock2D"] * levels}
    try:
        converted = convert_ldm_vae_checkpoint(placeholders, blocks)
    except KeyError as err:  # it indexes an up-sampler's bias directly once the weight is there
        raise ValueError(f"ae.safetensors has no {err.args[0]!r} (BFL FLUX layout)") from None
    # (A down-sampler's missing bias comes back as None: left out, so it is reported missing.)
    return {k: (names[int(v.reshape(-1)[0])], tuple(v.shape)) for k, v in converted.items() if v is not None}


def bfl_to_diffusers_key(name: str, levels: int) -> str | None:
    """The diffusers ``AutoencoderKL`` name diffusers' converter gives one BFL key (``None``: it drops it)."""
    stem, _, kind = name.rpartition(".")
    sibling = {"weight": f"{stem}.bias", "bias": f"{stem}.weight"}.get(kind)  # the converter moves samplers' pairs
    shapes = {name: (1,), **({sibling: (1,)} if sibling else {})}
    found = [k for k, (source, _) in diffusers_names(shapes, levels).items() if source == name]
    return found[0] if found else None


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

    Every BFL tensor must map (diffusers' converter, :func:`diffusers_names`) onto the diffusers model
    one-to-one with the expected shape (1x1 attention convs become Linear weights); anything else raises
    ``ValueError`` listing the keys. ``dtype``: output dtype (default: keep). NaN / infinite tensors are refused
    unless ``allow_non_finite``. Returns the diffusers config. Tensors are streamed (the VAE is written as one
    file).
    """
    from diffusers import AutoencoderKL

    out_dir = Path(out_dir)
    with SafetensorsReader.from_path(src) as reader:
        shapes = reader.shapes()
        config = bfl_vae_config(shapes, **config_kwargs)
        with torch.device("meta"):
            model = AutoencoderKL(**config)
        wanted = {k: tuple(v.shape) for k, v in model.state_dict().items()}
        mapping, unexpected, mismatched = {}, [], []
        for target, (name, shape) in diffusers_names(shapes, len(config["block_out_channels"])).items():
            if target not in wanted or name in mapping.values():
                unexpected.append(name)
                continue
            if shape != wanted[target] or math.prod(shape) != math.prod(shapes[name]):  # only 1x1 convs shrink
                mismatched.append(f"{name} {list(shapes[name])} -> {target} expects {list(wanted[target])}")
            mapping[target] = name
        unexpected += sorted(set(shapes) - set(mapping.values()) - set(unexpected))  # dropped by the converter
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
