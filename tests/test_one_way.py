"""One way per chore (issue 19): the FLUX VAE key names come from diffusers' own LDM converter and every
mismatch is still named; the tiny FLUX-layout VAE has one factory (vega_hf.testing_utils) whose weights are the
ones the fixtures and recorded figures were made with."""

from __future__ import annotations

import hashlib

import pytest
import torch
from helpers import tiny_vae
from safetensors.torch import save_file
from test_conversion_fixtures import vae_tensors

from vega_hf.conversion.vae import convert_flux_vae
from vega_hf.testing_utils import TINY_VAE, tiny_flux_vae, tiny_flux_vae_config


def _digest(module) -> str:
    h = hashlib.sha256()
    for name, tensor in module.state_dict().items():
        h.update(name.encode())
        h.update(tensor.detach().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def test_the_tiny_vae_keeps_the_weights_tests_and_figures_were_made_with():
    # Recorded from the five separate factories this one replaced (tests/helpers.py, commands/plan.py,
    # training/assets.py, benchmarks/bench_plan.py, the TINY_VAE override): same config, same seed, same bits.
    assert _digest(tiny_vae()) == "3457c8c9e8e0589b" and _digest(tiny_vae(seed=1)) == "9d461dda6e684f1b"
    from diffusers import AutoencoderKL

    torch.manual_seed(0)
    assert _digest(AutoencoderKL(**TINY_VAE)) == "3457c8c9e8e0589b"
    from vega_hf.commands.plan import random_tiny_pipeline

    assert _digest(random_tiny_pipeline().vae) == "99a9da887916519d"
    from vega_hf.training.assets import sim_vae

    torch.manual_seed(5)
    assert _digest(sim_vae((8, 8, 16, 16))) == "205f24a0999c2931"
    assert not tiny_flux_vae().training and tiny_flux_vae().config.latent_channels == 16
    with pytest.raises(ValueError, match="block_out_channels"):
        tiny_flux_vae_config(block_out_channels=(8, 16, 16))


def _bfl(tmp_path, change) -> str:
    sd = vae_tensors(1)
    change(sd)
    path = tmp_path / "ae.safetensors"
    save_file(sd, str(path))
    return str(path)


def _attn_3x3(sd):
    sd["decoder.mid.attn_1.q.weight"] = sd["decoder.mid.attn_1.q.weight"].repeat(1, 1, 3, 3)


@pytest.mark.parametrize("change, named", [
    (lambda sd: sd.__setitem__("encoder.down.0.block.0.extra.weight", torch.zeros(2)),
     "unexpected ['encoder.down.0.block.0.extra.weight']"),
    (lambda sd: sd.__setitem__("encoder.quant_conv.weight", torch.zeros(1)), "unexpected ['encoder.quant_conv.weight']"),
    (lambda sd: sd.pop("decoder.up.1.block.0.conv1.bias"), "missing ['decoder.up_blocks.2.resnets.0.conv1.bias']"),
    (lambda sd: sd.pop("encoder.down.0.downsample.conv.bias"), "missing ['encoder.down_blocks.0.downsamplers.0.conv.bias']"),
    (lambda sd: sd.pop("decoder.up.1.upsample.conv.bias"), "no 'decoder.up.1.upsample.conv.bias'"),
    # diffusers' converter slices any 4-d attention weight to [:, :, 0, 0]; a 3x3 one must still be refused
    (_attn_3x3, "mis-shaped ['decoder.mid.attn_1.q.weight"),
])
def test_every_mismatch_of_the_bfl_file_is_named(tmp_path, change, named):
    with pytest.raises(ValueError, match="ae.safetensors") as err:
        convert_flux_vae(_bfl(tmp_path, change), tmp_path / "vae")
    assert named in str(err.value)


def test_the_converted_folder_loads_strictly(tmp_path):
    from diffusers import AutoencoderKL

    config = convert_flux_vae(_bfl(tmp_path, lambda sd: None), tmp_path / "vae", dtype=torch.bfloat16)
    from safetensors.torch import load_file

    vae, info = AutoencoderKL.from_pretrained(tmp_path / "vae", output_loading_info=True)
    assert not any(info.values()) and config["use_quant_conv"] is False
    stored = load_file(str(tmp_path / "vae" / "diffusion_pytorch_model.safetensors"))
    assert {t.dtype for t in stored.values()} == {torch.bfloat16} and len(stored) == len(vae.state_dict())
