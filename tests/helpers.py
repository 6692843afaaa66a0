"""Shared test factories: a real small tokenizer trained offline, the tiny Vega config / model, a tiny FLUX-style
diffusers AutoencoderKL, and random training samples. Nothing here touches the network or a hub."""

from __future__ import annotations

import torch

from vega_hf.models.vega.configuration_vega import VegaConfig
from vega_hf.models.vega.modeling_vega import VegaModel
from vega_hf.models.vega.packing import pack
from vega_hf.models.vega.sequence import build_training_sample, select_future_index
from vega_hf.models.vega.tokenization import SAMPLE_INSTRUCTIONS, offline_tokenizer
from vega_hf.testing_utils import tiny_flux_vae

INSTRUCTIONS = list(SAMPLE_INSTRUCTIONS)


def tiny_tokenizer(vocab_size: int = 320):
    """A byte-level BPE tokenizer trained on the prompt template and a few instructions (ids 0..6 = markers)."""
    return offline_tokenizer(vocab_size)


def tiny_config(**overrides) -> VegaConfig:
    return VegaConfig.tiny(**overrides)


def tiny_model(seed: int = 0, attn_implementation: str = "eager", **overrides) -> VegaModel:
    """A randomly initialised tiny VegaModel (deterministic in ``seed``), in eval mode."""
    torch.manual_seed(seed)
    config = tiny_config(**overrides)
    config._attn_implementation = attn_implementation
    return VegaModel(config).eval()


def tiny_vae(seed: int = 0):
    """diffusers AutoencoderKL with the FLUX layout scaled down (:func:`vega_hf.testing_utils.tiny_flux_vae`):
    16 latent channels, no quant convs, 8x downsampling (4 blocks), scale / shift of FLUX."""
    return tiny_flux_vae(seed)


def random_inputs(config: VegaConfig, generator: torch.Generator, frames: int | None = None) -> dict:
    """Random model inputs of one sample at the config's image sizes (16:9 frames)."""
    frames = config.frames_per_sequence if frames is None else frames
    vae_w = config.vae_image_max_size // config.vae_stride * config.latent_patch_size  # latent width
    vae_h = max(config.latent_patch_size, vae_w * 9 // 16 // config.latent_patch_size * config.latent_patch_size)
    p = config.vision_config.patch_size
    vit_w = config.vit_image_max_size // p * p
    vit_h = max(p, round(vit_w * 9 / 16 / p) * p)
    out = {
        "history_latents": torch.randn(frames, config.latent_channels, vae_h, vae_w, generator=generator),
        "history_pixels": torch.rand(frames, 3, vit_h, vit_w, generator=generator) * 2 - 1,
        "target_actions": torch.randn(config.action_horizon, config.action_dim, generator=generator),
        "past_actions": None,
        "future_latent": None,
    }
    if config.history_actions == "interleave":
        out["past_actions"] = torch.randn(frames - 1, config.action_dim, generator=generator)
    if config.world_model != "none":
        out["future_latent"] = torch.randn(config.latent_channels, vae_h, vae_w, generator=generator)
    return out


def training_batch(config: VegaConfig, tokenizer, num_samples: int = 2, seed: int = 0,
                   condition_dropout: bool = True):
    """A packed batch of random training samples (instructions cycle through INSTRUCTIONS)."""
    g = torch.Generator().manual_seed(seed)
    samples = []
    for i in range(num_samples):
        inputs = random_inputs(config, g)
        samples.append(build_training_sample(
            config, tokenizer, instruction=INSTRUCTIONS[i % len(INSTRUCTIONS)],
            future_index=select_future_index(config, g) if config.world_model != "none" else None,
            generator=g, condition_dropout=condition_dropout, **inputs))
    return pack(samples, config)


def frames(seed: int = 0, n: int = 4, size=(128, 72)) -> list:
    """``n`` random (3, H, W) float frames in [0, 1] of ``size`` (W, H): one scene's history for pipeline tests."""
    g = torch.Generator().manual_seed(seed)
    return [torch.rand(3, size[1], size[0], generator=g) for _ in range(n)]


def tiny_pipeline(tok, seed: int = 0, **overrides):
    """A VegaPipeline of :func:`tiny_model` (``overrides`` go to its config), :func:`tiny_vae` and ``tok``, with
    the zero-initialised image head (BAGEL's llm2vae) given random weights so image outputs carry a signal."""
    from diffusers import FlowMatchEulerDiscreteScheduler

    from vega_hf import VegaPipeline

    model = tiny_model(seed=seed, **overrides)
    with torch.no_grad():
        model.llm2vae.weight.normal_(0, 0.2, generator=torch.Generator().manual_seed(seed))
    pipe = VegaPipeline(model, tiny_vae(), FlowMatchEulerDiscreteScheduler(shift=3.0), tok)
    pipe.set_progress_bar_config(disable=True)
    return pipe
