"""The training loss of one sample packed by the authors' data code (their DriveDatasetBackend + DriveDataset +
collate_wrapper, no condition dropout, predict_image=True), and their ``Bagel.forward`` in train mode.

Their loss arithmetic (train/train.py, one process): ``mse_act.mean(-1).sum() / n_action_loss_tokens`` +
``mse.mean(-1).sum() / n_image_loss_tokens``, both weights 1.0. The timesteps their packer draws with
``np.random.randn`` (seeded here) and the noises their forward draws with ``torch.randn_like`` (intercepted on
their module's ``torch``) are recorded, so the test can feed the same values to vega-hf.
"""

from __future__ import annotations

import pickle
import tempfile
from pathlib import Path

import frames as fr
import numpy as np
import torch


def _dataset(ns, tokenizer, new_token_ids, blobs: Path, history_actions: str):
    paths = [{"cam_f0": f"wide_{min(i, 3) if i < 4 else 0}.png"} for i in range(12)]
    paths[fr.FUTURE_INDEX] = {"cam_f0": "wide_4.png"}  # frames/wide_4.png is the +4 s frame
    sample = {"frame_paths": paths, "trajectory": fr.trajectory().tolist(),
              "texts": {"oracle_instruction": fr.INSTRUCTION}}
    pkl = blobs / "train.pkl"
    with open(pkl, "wb") as fh:  # their backend reads a pickle; it stays in a temporary folder
        pickle.dump({"token0": sample}, fh)
    backend = dict(dataset_path=str(pkl), sensor_blobs_path=str(blobs),
                   image_transform_args=dict(max_image_size=256, min_image_size=128, image_stride=16),
                   vit_image_transform_args=dict(max_image_size=224, min_image_size=112, image_stride=14),
                   history_actions=history_actions, p_instructions=[("oracle_instruction", 1.0)], predict_image=True,
                   text_cond_dropout_prob=0.0, vis_cond_dropout_prob=0.0, act_cond_dropout_prob=0.0)
    cfg = ns.drive_dataset.DataConfig(backend_args=backend)
    cfg.vit_patch_size, cfg.max_num_patch_per_side, cfg.vae_image_downsample, cfg.max_latent_size = 14, 70, 16, 32
    ds = ns.drive_dataset.DriveDataset(cfg, tokenizer=tokenizer, special_tokens=new_token_ids, local_rank=0,
                                       world_size=1, num_workers=1)
    ds.set_epoch(0)
    return ds


def _finite(t: torch.Tensor) -> torch.Tensor:
    vals = t[torch.isfinite(t)].unique()
    assert vals.numel() == 1, vals
    return vals.float()


def record(ns, model, vae, tokenizer, new_token_ids, out: Path, seed: int, history_actions: str = "none"):
    """Pack, encode and run one training sample (``history_actions`` "none" or "interleave": a 1-step clean
    past-action block after each history frame but the last); returns (tensors, meta)."""
    np.random.seed(seed)
    with tempfile.TemporaryDirectory() as tmp:
        blobs = Path(tmp)
        for f in (out / "frames").glob("wide_*.png"):
            (blobs / f.name).write_bytes(f.read_bytes())
        ds = _dataset(ns, tokenizer, new_token_ids, blobs, history_actions)
        batch = ns.drive_dataset.collate_wrapper()([next(iter(ds))])
    data = batch.to_dict()
    data.pop("batch_data_indexes")
    data.pop("ce_loss_weights", None)
    images = data.pop("padded_images")
    with torch.no_grad():
        data["padded_latent"] = vae.encode(images)
    proxy = ns.bagel_action.torch  # their module's torch (release_patches.Float32Torch)
    gen = torch.Generator().manual_seed(seed)
    noises = []

    def randn_like(x):
        noises.append(torch.randn(x.shape, generator=gen, dtype=x.dtype))
        return noises[-1]

    proxy.randn_like = randn_like
    model.train()
    try:
        with torch.no_grad():
            loss_dict = model(**data)
    finally:
        model.eval()
        del proxy.randn_like
    mse_act = loss_dict["mse_act"].mean(dim=-1).sum() / len(data["action_mse_loss_indexes"])
    mse = loss_dict["mse"].mean(dim=-1).sum() / len(data["mse_loss_indexes"])
    img_noisy = torch.isfinite(data["packed_timesteps"])  # -inf marks clean blocks (t = sigmoid(-inf) = 0)
    act_noisy = torch.isfinite(data["action_timesteps"])
    tensors = {
        "packed_text_ids": data["packed_text_ids"], "packed_position_ids": data["packed_position_ids"],
        "packed_vit_token_indexes": data["packed_vit_token_indexes"],
        "packed_vae_token_indexes": data["packed_vae_token_indexes"],
        "packed_act_token_indexes": data["packed_act_token_indexes"],
        # The packer's N(0, 1) draw per loss block.
        "image_timestep_raw": _finite(data["packed_timesteps"]), "action_timestep_raw": _finite(data["action_timesteps"]),
        "action_tokens": data["vae_action_tensors"].float(), "action_noisy": act_noisy,
        "image_noise": noises[0].float()[img_noisy], "action_noise": noises[1].float()[act_noisy],
        "action_mse": loss_dict["mse_act"].float(), "image_mse": loss_dict["mse"].float(),
    }
    if history_actions == "none":  # the encoders' inputs / outputs once (the same frames in both samples)
        tensors["padded_latent"] = data["padded_latent"].float()
        tensors["vit_tokens_frame0"] = data["packed_vit_tokens"][:int(data["vit_token_seqlens"][0])].float()
    template = ns.drive_dataset_backend.INSTRUCTION_TEMPLATE if history_actions == "none" else \
        ns.drive_dataset_backend.INSTRUCTION_ACTION_TEMPLATE
    meta = {"action_loss": float(mse_act), "image_loss": float(mse), "loss": float(mse_act + mse),
            "sequence_length": int(data["sequence_length"]), "history_actions": history_actions,
            "prompt_template": template, "note": (
                "image_noise / action_noise: the rows of the noisy (loss) blocks; their forward draws one row per "
                "VAE / action token of the sequence, the clean rows having t = 0")}
    return tensors, meta
