"""Small synthetic inputs for training tests and smoke runs: rows of the shared example schema with random
images and simple constant-curvature trajectories (no sim needed), and overrides that turn any recipe into
a two-step run of the tiny model on such rows.
"""

from __future__ import annotations

import numpy as np

from .data.instructions import annotate
from .data.schema import example_features
from .models.vega.tokenization import SAMPLE_INSTRUCTIONS

# VegaConfig fields a recipe may set that the tiny model keeps (the ablation switches); widths are dropped.
ABLATION_KEYS = ("planner_expert", "world_model", "history_actions", "interleave_length", "loss_type",
                 "image_timestep_shift", "text_dropout_prob", "vision_dropout_prob", "action_dropout_prob",
                 "action_loss_weight", "image_loss_weight")

FLUX_SCALE, FLUX_SHIFT = 0.3611, 0.1159  # FLUX.1's latent scaling / shift factors


def tiny_flux_vae_config(block_out_channels=(8, 16, 16, 16), layers_per_block: int = 1, norm_num_groups: int = 8,
                         sample_size: int = 64, scaling_factor: float = FLUX_SCALE, shift_factor: float = FLUX_SHIFT,
                         mid_block_add_attention: bool = True, latent_channels: int = 16) -> dict:
    """``AutoencoderKL`` keyword arguments of a FLUX-layout VAE: 4 encoder / decoder blocks (8x downsampling),
    16 latent channels, no quant convs. The defaults are the project's tiny test VAE; ``block_out_channels =
    (128, 256, 512, 512)``, ``layers_per_block = 2``, ``norm_num_groups = 32`` is the FLUX.1 geometry.
    Lists, not tuples, so the dict is also a JSON ``vae.random`` training override."""
    widths = [int(c) for c in block_out_channels]
    if len(widths) != 4:
        raise ValueError(f"block_out_channels: expected 4 entries (8x downsampling), got {widths}")
    return {"in_channels": 3, "out_channels": 3, "latent_channels": latent_channels, "block_out_channels": widths,
            "down_block_types": ["DownEncoderBlock2D"] * 4, "up_block_types": ["UpDecoderBlock2D"] * 4,
            "layers_per_block": layers_per_block, "norm_num_groups": norm_num_groups, "use_quant_conv": False,
            "use_post_quant_conv": False, "mid_block_add_attention": mid_block_add_attention,
            "scaling_factor": scaling_factor, "shift_factor": shift_factor, "sample_size": sample_size}


def tiny_flux_vae(seed: int | None = 0, **config):
    """A random-weight diffusers ``AutoencoderKL`` of :func:`tiny_flux_vae_config` (``**config``), in eval mode.

    ``seed``: ``torch.manual_seed(seed)`` first (deterministic weights); None draws from the current global RNG
    (a caller that seeds once and builds several modules in a fixed order)."""
    import torch
    from diffusers import AutoencoderKL

    if seed is not None:
        torch.manual_seed(seed)
    return AutoencoderKL(**tiny_flux_vae_config(**config)).eval()


# The tiny VAE as a training override (``vae.random``): the same model tests/helpers.py builds.
TINY_VAE = tiny_flux_vae_config()


def synthetic_trajectory(speed: float, yaw_rate: float) -> np.ndarray:
    """(14, 3) poses at 2 Hz, t = -1.5 ... +5 s, on a constant-curvature path through (0, 0, 0) at t0."""
    t = (np.arange(14) - 3) * 0.5
    heading = yaw_rate * t
    if abs(yaw_rate) < 1e-9:
        x, y = speed * t, np.zeros_like(t)
    else:
        r = speed / yaw_rate
        x, y = r * np.sin(heading), r * (1 - np.cos(heading))
    return np.stack([x, y, heading], -1)


def synthetic_rows(num: int = 8, seed: int = 0, image_size: tuple[int, int] = (64, 36)):
    """A ``datasets.Dataset`` of ``num`` rows of the example schema (random images, geometry "")."""
    import datasets
    from PIL import Image

    rng = np.random.default_rng(seed)
    w, h = image_size
    rows = []
    for i in range(num):
        poses = synthetic_trajectory(float(rng.uniform(0, 12)), float(rng.uniform(-0.2, 0.2)))
        labels, _ = annotate(poses, rng=rng)
        images = [Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)) for _ in range(12)]
        rows.append({
            "token": f"{seed:04x}{i:012x}", "scene_id": f"synthetic-{seed}", "history_images": images[:4],
            "future_images": images[4:], "poses": poses, "instruction": SAMPLE_INSTRUCTIONS[i % len(SAMPLE_INSTRUCTIONS)],
            "instruction_source": "rule_based", "labels": labels.as_dict(), "intent": "",
            "ego_status": {"velocity": [float((poses[3, 0] - poses[2, 0]) / 0.5), 0.0], "acceleration": [0.0, 0.0],
                           "driving_command": [0, 1, 0, 0]},
            "camera": {"intrinsic": np.eye(3).tolist(), "sensor2ego_rotation": np.eye(3).tolist(),
                       "sensor2ego_translation": [1.5, 0.0, 1.5], "image_size": [w, h]},
            "geometry": "",
        })
    return datasets.Dataset.from_list(rows, features=example_features())


def tiny_overrides(data_path: str, output_dir: str, model_config: dict | None = None, steps: int = 2) -> list[str]:
    """Overrides that run any recipe as ``steps`` steps of the tiny model on a saved synthetic dataset."""
    import json

    keep = {k: v for k, v in (model_config or {}).items() if k in ABLATION_KEYS}
    return [
        "model.pretrained=null", "model.preset=tiny", f"model.config={json.dumps(keep)}",
        "model.activation_checkpointing=false", "model.attn_implementation=sdpa", "tokenizer.path=null", "tokenizer.offline_vocab_size=320",
        "vae.path=null", f"vae.random={json.dumps(TINY_VAE)}", "data.source=disk", f"data.path={data_path}",
        "data.split=train", "data.max_examples=null", f"training.max_steps={steps}", "training.batch_size=2",
        "training.gradient_accumulation_steps=1", "training.log_every=1", f"training.checkpoint_every={steps}",
        f"training.output_dir={output_dir}", "training.resume=none", "training.mixed_precision=null",
        "export.enabled=false", "export.model_card=null", "export.dir=null",
    ]
