"""Record the authors' Vega code on a tiny release checkpoint: the golden fixtures of tests/test_release_parity.py.

Run inside the oracle venv (README.md beside this file)::

    /work/oracle/release-venv/bin/python tools/release_oracle/run_oracle.py \
        --release-src /work/oracle/vega-release --out tests/fixtures/release_oracle

Writes ``OUT/release/`` (the tiny checkpoint in the release layout), ``OUT/frames/*.png``, ``OUT/oracle.json``
(settings, prompt, token ids, context lengths / RoPE ids, losses) and ``OUT/<scene>.safetensors`` (tensors).
Inference follows their ``inference_action.py`` / notebook settings: action CFG text 4, image 2,
``cfg_renorm_type="text_channel"``, interval [0, 1], 20 points with shift 3; the future image after the
predicted plan with the same scales (text 4, image 2, action 2) on a short grid (``--image-steps``).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import frames as fr  # noqa: E402
import recorders as rec  # noqa: E402
import release_patches as rp  # noqa: E402
import tiny_release as tr  # noqa: E402

ACTION_KWARGS = dict(cfg_text_scale=4.0, cfg_img_scale=2.0, cfg_act_scale=2.0, cfg_interval=[0.0, 1.0],
                     timestep_shift=3.0, num_timesteps=20, cfg_renorm_min=0.0, cfg_renorm_type="text_channel",
                     enable_taylorseer=False)


def _stack(xs):
    return torch.stack([x.float() if x.dtype != torch.uint8 else x for x in xs]).contiguous()


def run_scene(ns, inferencer, model, vae, name: str, prompt: str, seed: int, image_steps: int | None):
    """One scene through their inferencer; returns (tensors, meta)."""
    log = rec.Log()
    inferencer.vae_transform = rec.RecordingTransform(inferencer.vae_transform.inner, log, "vae")
    inferencer.vit_transform = rec.RecordingTransform(inferencer.vit_transform.inner, log, "vit")
    inferencer._log = log
    gen = torch.Generator().manual_seed(seed)
    lat_shape = None
    images = fr.scene_frames(name)
    noises = {"action": torch.randn(8, 3, generator=gen)}
    model._noises.clear()
    model._noises.update(noises)
    action = inferencer.inference_action(images=images, instruction=prompt, **ACTION_KWARGS)
    k = len(images)
    # Every frame is transformed / encoded twice (cond and no-text contexts): keep the first of each pair.
    out = {f"{kind}": _stack(log[kind][0::2][:k]) for kind in ("vae_uint8", "vit_uint8")}
    assert all(torch.equal(a, b) for a, b in zip(log["vae_pixels"][0::2], log["vae_pixels"][1::2]))
    # The float inputs are the uint8 images normalised ((x / 255 - 0.5) / 0.5): only the uint8 ones are kept.
    assert all(torch.allclose(p, (u.permute(2, 0, 1).float() / 255 - 0.5) / 0.5, atol=1e-6)
               for p, u in zip(log["vit_pixels"][0::2], out["vit_uint8"]))
    out["vae_latent"] = _stack(log["vae_latent"][0::2][:k])[:, 0]
    out["vit_output"] = _stack(log["vit_output"][0::2][:k])
    out["action_noise"] = noises["action"]
    for key in ("act_xt", "act_t", "act_branches", "act_guided"):
        out[key] = _stack(log[key])
    out["actions"] = action.float()
    normalizer = ns.trajectory.ActionProcessor(mean=ns.drive_dataset_backend.MEAN, std=ns.drive_dataset_backend.STD)
    out["poses"] = normalizer.denormalize(action.cpu().float()).float()
    ctx = log["action_contexts"][0]
    meta = {"prompt": prompt, "prompt_ids": inferencer.tokenizer.encode(prompt), "frame_size": list(images[0].size),
            "action_contexts": {c: {"kv_lens": v["kv_lens"], "ropes": v["ropes"]} for c, v in ctx.items()}}
    for c, v in ctx.items():  # a few rows of every layer (first, every 37th, last) + whole-tensor sums
        keys, values = v["kv"]
        length = keys.shape[1]
        rows = sorted(set(range(4)) | set(range(0, length, 37)) | set(range(length - 8, length)))
        out[f"kv_{c}_rows"] = torch.tensor(rows)
        out[f"kv_{c}_keys"], out[f"kv_{c}_values"] = keys[:, rows].contiguous(), values[:, rows].contiguous()
        meta["action_contexts"][c].update(length=length, key_abs_sum=float(keys.abs().sum()),
                                          value_abs_sum=float(values.abs().sum()))
    if image_steps:
        h, w = out["vae_uint8"].shape[1:3]
        lat_shape = (h // 16, w // 16)
        noises["image"] = torch.randn(lat_shape[0] * lat_shape[1], 64, generator=gen)
        model._noises.update(noises)
        decoded = []
        orig = vae.decode
        vae.decode = lambda z: decoded.append((z.clone(), orig(z))) or decoded[-1][1]
        kwargs = dict(ACTION_KWARGS, num_timesteps=image_steps)
        img = inferencer.inference_image(images=images, instruction=prompt, action=action, **kwargs)
        vae.decode = orig
        out["image_noise"] = noises["image"]
        for key in ("img_xt", "img_t", "img_branches", "img_guided"):
            out[key] = _stack(log[key])
        out["image_branches_step0"] = out.pop("img_branches")[0]
        out["image_latent"] = decoded[0][0][0].float()  # (C, h, w) final model latent (scale * (z - shift))
        out["image_decoded"] = decoded[0][1][0].float()  # (3, H, W), the decoder's raw output (about [-1, 1])
        meta["image_uint8_sum"] = int(__import__("numpy").asarray(img).astype("int64").sum())
        ictx = log["image_contexts"][0]
        meta["image_contexts"] = {c: {"kv_lens": v["kv_lens"], "ropes": v["ropes"]} for c, v in ictx.items()}
        meta["image_steps"] = image_steps
        meta["latent_grid"] = list(lat_shape)
    return out, meta


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--release-src", default="/work/oracle/vega-release", help="extracted authors' code")
    ap.add_argument("--out", default=str(HERE.parents[1] / "tests" / "fixtures" / "release_oracle"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--image-steps", type=int, default=4, help="points of the future-image grid (N - 1 evaluations)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    ns = rp.import_release(args.release_src)
    release = out / "release"
    prompt = ns.drive_dataset_backend.INSTRUCTION_TEMPLATE.format(instruction=fr.INSTRUCTION)
    tr.write_tokenizer(release, [prompt, ns.drive_dataset_backend.DEFAULT_INSTRUCTION, fr.INSTRUCTION] * 4)
    model, vae, _ = tr.build_model(ns, args.seed)
    tr.save_release(release, model, vae)
    tr.load_release(release, model, vae)  # run on the stored values
    rp.posterior_mean(vae)
    tokenizer = ns.qwen2.Qwen2Tokenizer.from_pretrained(str(release))
    tokenizer, new_token_ids, _ = ns.data_utils.add_special_tokens(tokenizer)
    vae_t, vit_t = ns.transforms.ImageTransform(256, 128, 16), ns.transforms.ImageTransform(224, 112, 14)
    log0 = rec.Log()
    inferencer = ns.inferencer.InterleaveInferencerAction(
        model=model, vae_model=vae, tokenizer=tokenizer, vae_transform=rec.RecordingTransform(vae_t, log0, "vae"),
        vit_transform=rec.RecordingTransform(vit_t, log0, "vit"), new_token_ids=new_token_ids, device="cpu")
    model._noises = {}
    rec.inject_noise(model, model._noises)
    rec.record_flow(model, _LogProxy(inferencer))
    rec.record_vae(vae, _LogProxy(inferencer))
    rec.record_vit(model, _LogProxy(inferencer))
    rec.record_contexts(inferencer, _LogProxy(inferencer))
    (out / "frames").mkdir(parents=True, exist_ok=True)
    meta = {"release_commit": (Path(args.release_src) / ".release_commit").read_text().strip()
            if (Path(args.release_src) / ".release_commit").is_file() else None,
            "versions": {"torch": torch.__version__, "transformers": __import__("transformers").__version__,
                         "python": platform.python_version()},
            "settings": ACTION_KWARGS, "new_token_ids": new_token_ids, "instruction": fr.INSTRUCTION,
            "mean": ns.drive_dataset_backend.MEAN, "std": ns.drive_dataset_backend.STD, "scenes": {}}
    # Their eval dataset formats the template with DEFAULT_INSTRUCTION when a scene has no instruction.
    default = ns.drive_dataset_backend.INSTRUCTION_TEMPLATE.format(instruction=ns.drive_dataset_backend.DEFAULT_INSTRUCTION)
    meta["default_prompt"], meta["default_prompt_ids"] = default, tokenizer.encode(default)
    for i, name in enumerate(fr.SCENES):
        for j, f in enumerate(fr.scene_frames(name, with_future=name == "wide")):
            f.save(out / "frames" / f"{name}_{j}.png", optimize=True)
        tensors, m = run_scene(ns, inferencer, model, vae, name, prompt, args.seed + 1 + i,
                               args.image_steps if name == "wide" else None)
        # Keep the fixture small: the uint8 model inputs of the first and last frame (the latents of all).
        keep = [0, 3] if name == "wide" else [0]
        for key in ("vae_uint8", "vit_uint8"):
            tensors[key] = tensors[key][keep].contiguous()
        m["uint8_frames"] = keep
        save_file(tensors, str(out / f"{name}.safetensors"))
        meta["scenes"][name] = m
    import oracle_training

    for j, history in enumerate(("none", "interleave")):
        name = "training" if history == "none" else f"training_{history}"
        tensors, m = oracle_training.record(ns, model, vae, tokenizer, new_token_ids, out, args.seed + 10 + j, history)
        save_file(tensors, str(out / f"{name}.safetensors"))
        meta[name] = m
    (out / "oracle.json").write_text(json.dumps(meta, indent=1) + "\n")
    print(json.dumps({k: v for k, v in meta.items() if k != "scenes"}, indent=1)[:2000])


class _LogProxy(dict):
    """A log that forwards to the inferencer's current per-scene log (recorders are installed once)."""

    def __init__(self, inferencer):
        super().__init__()
        self._inf = inferencer

    def __getitem__(self, key):
        return self._inf._log[key]


if __name__ == "__main__":
    main()
