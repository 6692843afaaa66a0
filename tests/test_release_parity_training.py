"""Golden training loss: one sample packed by the authors' data code (their DriveDatasetBackend + DriveDataset,
no condition dropout, world model on; without past actions and with interleaved past actions) and their
``Bagel.forward`` loss, against vega-hf's packing and training forward on the converted checkpoint with the same
frames, instruction, actions, timesteps and noise (fixtures: tests/fixtures/release_oracle/training*.safetensors,
recorded by tools/release_oracle).

Compared: the VAE latents and ViT patches of the training path (ViT from the full frame), the packed layout
(text ids with every marker, RoPE ids, where the ViT / VAE / action tokens sit), the per-token squared errors
(1e-4) and the action, image and total losses (1e-5).
"""

from __future__ import annotations

import pytest
import torch
from PIL import Image
from safetensors.torch import load_file
from test_release_parity import FIX, META, converted  # noqa: F401  (module fixture)

from vega_hf import VegaPipeline
from vega_hf.models.vega.image_processing import resize_frame, vae_encode
from vega_hf.models.vega.packing import pack
from vega_hf.models.vega.sequence import build_training_sample

LOSS_TOL, TOKEN_TOL, ENCODER_TOL = 1e-5, 1e-4, 1e-4


def _release_patches(x: torch.Tensor, patch: int = 14) -> torch.Tensor:
    """(3, H, W) -> (N, p p 3) patches flattened as (row-in-patch, col-in-patch, channel), row-major grid."""
    c, h, w = x.shape
    return torch.einsum("chpwq->hwpqc", x.reshape(c, h // patch, patch, w // patch, patch)).reshape(-1, patch * patch * c)


def _release_noise(fx) -> dict:
    """The release's t (sigmoid of the packer's N(0, 1) draw, no shift: their training default) and noise rows
    of the noisy blocks, in the form of ``VegaModel.forward(noise=...)``."""
    return {"action_t": torch.sigmoid(fx["action_timestep_raw"]), "image_t": torch.sigmoid(fx["image_timestep_raw"]),
            "action_eps": fx["action_noise"], "image_eps": fx["image_noise"]}


def training_rows(pipe, variant: str = "training") -> list[tuple[str, float, float]]:
    """Stages of the training sample ``variant`` ("training": no past actions; "training_interleave": a clean
    1-step past-action block after each history frame but the last, the release's INSTRUCTION_ACTION_TEMPLATE)."""
    fx, base = load_file(str(FIX / f"{variant}.safetensors")), load_file(str(FIX / "training.safetensors"))
    meta, config, model = META[variant], pipe.model.config, pipe.model
    past = None
    if meta["history_actions"] == "interleave":
        config.history_actions, config.prompt_template = "interleave", meta["prompt_template"]
        past = fx["action_tokens"][:3]  # the packer's first three action rows: the past deltas
    images = [Image.open(FIX / "frames" / f"wide_{k}.png").convert("RGB") for k in range(5)]  # 4 history + future
    rows = []
    with torch.no_grad():
        vae_px = torch.stack([resize_frame(config, im, "vae") for im in images])
        latents = vae_encode(pipe.vae, vae_px).float()
    vit_px = torch.stack([resize_frame(config, im, "vit") for im in images[:4]])
    rows.append(("training VAE latents", _d(latents, base["padded_latent"]), ENCODER_TOL))
    rows.append(("training ViT patches (frame 0)", _d(_release_patches(vit_px[0]), base["vit_tokens_frame0"]), 1e-6))
    blocks = build_training_sample(config, pipe.tokenizer, history_latents=latents[:4], history_pixels=vit_px,
                                   instruction=META["instruction"], target_actions=fx["action_tokens"][fx["action_noisy"]],
                                   future_latent=latents[4], future_index=7, past_actions=past,
                                   generator=torch.Generator().manual_seed(0), condition_dropout=False)
    packed = pack([blocks], config)
    for name, ours, ref in (("text ids", packed.text_ids, fx["packed_text_ids"]),
                            ("RoPE ids", packed.position_ids, fx["packed_position_ids"]),
                            ("ViT token positions", packed.vit_index, fx["packed_vit_token_indexes"]),
                            ("VAE token positions", packed.vae_index, fx["packed_vae_token_indexes"]),
                            ("action token positions", packed.action_index, fx["packed_act_token_indexes"])):
        same = ours.shape == ref.shape and torch.equal(ours.long(), ref.long())
        rows.append((f"packed {name}", 0.0 if same else float("inf"), 0.0))
    with torch.no_grad():
        out = model(packed, noise=_release_noise(fx))
    act_target, img_target = out.action_target, out.image_target
    rows.append(("action squared errors", _d((out.action_prediction - act_target) ** 2, fx["action_mse"]), TOKEN_TOL))
    rows.append(("image squared errors", _d((out.image_prediction - img_target) ** 2, fx["image_mse"]), TOKEN_TOL))
    for name, key in (("action loss", "action_loss"), ("image loss", "image_loss"), ("total loss", "loss")):
        rows.append((name, abs(float(getattr(out, key)) - meta[key]), LOSS_TOL))
    return rows


def _d(a, b) -> float:
    a, b = torch.as_tensor(a).detach().double(), torch.as_tensor(b).detach().double()
    return float((a - b).abs().max()) if a.shape == b.shape else float("inf")


def _report(rows) -> str:
    return "\n".join(f"{'FAIL' if not d <= t else 'ok  '} {n}: {d:.3g} (tol {t:g})" for n, d, t in rows)


@pytest.mark.parametrize("variant", ["training", "training_interleave"])
def test_training_loss_matches_the_authors_code(converted, variant):  # noqa: F811
    rows = training_rows(VegaPipeline.from_pretrained(converted), variant)
    print(_report(rows))
    assert all(d <= t for _, d, t in rows), f"{variant}: training stages that differ from the release:\n{_report(rows)}"


@pytest.mark.parametrize("variant", ["training", "training_interleave"])
def test_training_negative_control(converted, variant):  # noqa: F811
    """The marker routing of vega-hf 0.1 (markers through the act expert) changes the training loss: the
    release's markers are und tokens, also those of the interleaved past-action blocks."""
    pipe = VegaPipeline.from_pretrained(converted)
    pipe.model.config.action_marker_expert = "act"
    rows = training_rows(pipe, variant)
    print(_report(rows))
    assert any(not d <= t for n, d, t in rows if "loss" in n), _report(rows)
