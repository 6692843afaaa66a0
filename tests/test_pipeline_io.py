"""VegaPipeline save / load (VegaPipeline and DiffusionPipeline), dtype, bad inputs, truncation, `vega-hf plan`."""

import json
import sys

import numpy as np
import pytest
import torch
from diffusers import DiffusionPipeline, FlowMatchEulerDiscreteScheduler
from helpers import INSTRUCTIONS, frames, tiny_model, tiny_pipeline, tiny_tokenizer, tiny_vae
from PIL import Image

from vega_hf.commands import cli
from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline


@pytest.fixture(scope="module")
def tok():
    return tiny_tokenizer()


@pytest.fixture(scope="module")
def pipe(tok):
    # sdpa: the attention a reloaded model gets by default (eager vs sdpa differ by float rounding).
    return tiny_pipeline(tok, attn_implementation="sdpa")


def _plan(p, **kw):
    args = dict(num_inference_steps=3, num_trajectories=2, generate_future_image=True, future_num_inference_steps=3,
                generator=torch.Generator().manual_seed(0), output_type="pt")
    return p(frames(1), INSTRUCTIONS[1], **{**args, **kw})


def test_save_load_round_trip_is_bit_identical(pipe, tmp_path, monkeypatch):
    ref = _plan(pipe)
    pipe.save_pretrained(tmp_path)
    for name in ("model_index.json", "vega_pipeline.py", "model/model.safetensors", "model/config.json",
                 "vae/diffusion_pytorch_model.safetensors", "scheduler/scheduler_config.json",
                 "tokenizer/tokenizer.json"):
        assert (tmp_path / name).is_file(), name
    assert json.loads((tmp_path / "model_index.json").read_text())["_class_name"] == ["vega_pipeline", "VegaPipeline"]
    loaded = VegaPipeline.from_pretrained(tmp_path)
    loaded.set_progress_bar_config(disable=True)
    out = _plan(loaded)
    assert torch.equal(out.actions, ref.actions) and torch.equal(out.future_images, ref.future_images)
    for (n, a), (_, b) in zip(pipe.model.state_dict().items(), loaded.model.state_dict().items()):
        assert torch.equal(a, b), n
    assert loaded.tokenizer.get_vocab() == pipe.tokenizer.get_vocab()
    # The generic loader needs the shim module and explicit trust; keep its module cache out of $HOME.
    import diffusers.utils.dynamic_modules_utils as dyn

    monkeypatch.setattr(dyn, "HF_MODULES_CACHE", str(tmp_path / "hf_modules"))
    monkeypatch.setattr(sys, "path", list(sys.path))
    with pytest.raises(ValueError, match="trust_remote_code"):
        DiffusionPipeline.from_pretrained(tmp_path)
    generic = DiffusionPipeline.from_pretrained(tmp_path, trust_remote_code=True)
    assert type(generic) is VegaPipeline
    generic.set_progress_bar_config(disable=True)
    assert torch.equal(_plan(generic).actions, ref.actions)


def test_from_pretrained_dtype(pipe, tmp_path):
    pipe.save_pretrained(tmp_path)
    half = VegaPipeline.from_pretrained(tmp_path, dtype=torch.bfloat16)
    half.set_progress_bar_config(disable=True)
    assert half.model.dtype == torch.bfloat16 and half.vae.dtype == torch.bfloat16
    out = _plan(half)
    assert torch.isfinite(out.trajectories).all() and torch.isfinite(out.future_images).all()
    ref = _plan(pipe)
    # Same model, bf16 rounding only: measured 0.006 on normalised actions of std ~1 (3 steps, 2 plans); bf16 keeps
    # 8 bits of mantissa (relative 4e-3), so 0.05 leaves room for rounding but not for a wrong computation.
    assert (out.actions.float() - ref.actions).abs().max() < 0.05


BAD_CALLS = [
    (dict(images=frames(n=3)), r"images\[0\]: expected 4 history frames"),
    (dict(images=frames()[:3] + frames(size=(96, 54))[:1]), r"images: all frames of a call must have one size"),
    (dict(images=[Image.new("L", (128, 72))] * 4), r"images\[0\]\[0\]: expected an RGB image"),
    (dict(images=[Image.new("RGB", (1000, 20))] * 4), r"images\[0\]\[0\]: size 1000x20"),
    (dict(images=[Image.new("RGB", (8, 8))] * 4), r"images\[0\]\[0\]: size 8x8"),
    (dict(images=[torch.full((3, 72, 128), 2.0)] * 4), r"images\[0\]\[0\]: a float tensor frame"),
    (dict(images=[np.zeros((72, 128, 4), np.uint8)] * 4), r"images\[0\]\[0\]: expected a \(H, W, 3\) uint8"),
    (dict(images="frame.png"), r"images: expected a list"),
    (dict(images=[frames(), frames()], instruction=["a", "b", "c"]), r"instruction: got 3 instructions for 2"),
    (dict(instruction=""), r"instruction\[0\]: expected a non-empty"),
    (dict(instruction=[3]), r"instruction\[0\]: expected a string"),
    (dict(past_actions=np.zeros((3, 3))), r"past_actions: this model was trained without past actions"),
    (dict(text_guidance_scale=0.5), r"text_guidance_scale: expected a finite guidance scale >= 1"),
    (dict(image_guidance_scale=float("nan")), r"image_guidance_scale"),
    (dict(generate_future_image=True, future_action_guidance_scale=0.9), r"future_action_guidance_scale"),
    (dict(num_inference_steps=1), r"num_inference_steps: expected an integer >= 2"),
    (dict(generate_future_image=True, future_num_inference_steps=1), r"future_num_inference_steps"),
    (dict(timestep_shift=0.0), r"timestep_shift"),
    (dict(num_trajectories=0), r"num_trajectories"),
    (dict(latents=torch.zeros(1, 2, 8, 3)), r"latents: expected shape \(1, 1, 8, 3\)"),
    (dict(latents=torch.full((1, 1, 8, 3), float("inf"))), r"latents: expected finite"),
    (dict(generate_future_image=True, future_image_latents=torch.zeros(1, 16, 8, 8)), r"future_image_latents"),
    (dict(generator=[torch.Generator(), torch.Generator()]), r"generator: a list must hold one"),
    (dict(output_type="tensor"), r"output_type"),
    (dict(select="best"), r"select: expected a callable"),
    (dict(select=lambda scene, plans: 5), r"select: returned index 5"),
    (dict(scenes=[None, None]), r"scenes: expected a list with one entry per scene"),
    (dict(future_frame_index=3), r"future_frame_index: only used with"),
]


@pytest.mark.parametrize("kwargs,match", BAD_CALLS, ids=[m.split(":")[0].strip("\\r") for _, m in BAD_CALLS])
def test_bad_input_raises_value_error_naming_it(pipe, kwargs, match):
    args = dict(images=frames(), instruction=INSTRUCTIONS[1], num_inference_steps=2)
    with pytest.raises(ValueError, match=match):
        pipe(**{**args, **kwargs})


def test_bad_past_actions_with_interleaved_history(tok):
    p = tiny_pipeline(tok, history_actions="interleave")
    base = dict(images=frames(), instruction=INSTRUCTIONS[1], num_inference_steps=2)
    with pytest.raises(ValueError, match=r"past_actions: required"):
        p(**base)
    bad = np.zeros((3, 3))
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match=r"past_actions: expected finite"):
        p(**base, past_actions=bad)
    with pytest.raises(ValueError, match=r"past_actions: expected shape \(1, 3, 3\)"):
        p(**base, past_actions=np.zeros((2, 3)))
    out = p(**base, past_actions=np.zeros((3, 3)))  # the good case runs
    assert out.trajectories.shape == (1, 1, 8, 3)


def test_bad_components_and_world_model(tok):
    with pytest.raises(ValueError, match="vae: expected 16 latent channels"):
        from diffusers import AutoencoderKL

        VegaPipeline(tiny_model(), AutoencoderKL(latent_channels=4, block_out_channels=(8,), norm_num_groups=8),
                     FlowMatchEulerDiscreteScheduler(), tok)
    with pytest.raises(ValueError, match="tokenizer and config disagree"):
        VegaPipeline(tiny_model(im_start_token_id=9), tiny_vae(), FlowMatchEulerDiscreteScheduler(), tok)
    no_wm = tiny_pipeline(tok, world_model="none")
    with pytest.raises(ValueError, match="generate_future_image: this model has no world model"):
        no_wm(frames(), INSTRUCTIONS[1], num_inference_steps=2, generate_future_image=True)


def test_long_instruction_is_truncated_with_a_warning(pipe, caplog):
    limit = pipe.model.config.max_instruction_tokens
    long = " ".join(["turn left and keep the lane"] * limit)
    args = dict(images=frames(), num_inference_steps=2, generator=torch.Generator().manual_seed(0), output_type="pt")
    with caplog.at_level("WARNING"):
        a = pipe(instruction=long, **args)
    assert any(f"max_instruction_tokens={limit}" in r.getMessage() and "truncated" in r.getMessage()
               for r in caplog.records)
    args["generator"] = torch.Generator().manual_seed(0)
    b = pipe(instruction=long + " and then stop at once", **args)  # differs only beyond the limit
    assert torch.equal(a.actions, b.actions)
    caplog.clear()
    args["generator"] = torch.Generator().manual_seed(0)
    with caplog.at_level("WARNING"):
        pipe(instruction=INSTRUCTIONS[1], **args)
    assert not any("truncated" in r.getMessage() for r in caplog.records)


def test_cli_plan_random_tiny_synthetic(tmp_path, capsys):
    out_json = tmp_path / "plan.json"
    rc = cli.main(["plan", "--random-tiny", "--source", "synthetic", "--steps", "3", "--num-trajectories", "2",
                   "--instruction", "Turn left at the next intersection.", "--output", str(out_json)])
    text = capsys.readouterr().out
    assert rc == 0 and "RANDOM weights" in text and "trajectory 1" in text and "synthetic frames" in text
    record = json.loads(out_json.read_text())
    assert record["random_weights"] is True and np.asarray(record["trajectories"]).shape == (2, 8, 3)


def test_cli_plan_from_folder_and_image_files(pipe, tmp_path, capsys):
    pipe.save_pretrained(tmp_path / "pipe")
    paths = []
    for i, f in enumerate(frames(3)):
        paths.append(str(tmp_path / f"f{i}.png"))
        Image.fromarray((f.permute(1, 2, 0).numpy() * 255).astype(np.uint8)).save(paths[-1])
    fut = tmp_path / "future.png"
    rc = cli.main(["plan", "--pipeline", str(tmp_path / "pipe"), "--images", *paths, "--instruction", "Turn right.",
                   "--steps", "3", "--future-image", str(fut), "--future-steps", "3"])
    text = capsys.readouterr().out
    assert rc == 0 and "RANDOM" not in text and "4 image files" in text and "trajectory 0" in text
    with Image.open(fut) as im:
        assert im.size == (64, 32)
    # A ValueError of the command is one line on stderr and exit status 2 (vega_hf.commands.cli.main).
    assert cli.main(["plan", "--pipeline", str(tmp_path / "pipe"), "--steps", "3"]) == 2
    assert capsys.readouterr().err.startswith("vega-hf plan: error: --images")


def test_cli_plan_random_tiny_on_a_sim_scene(capsys):
    pytest.importorskip("vega_hf.sim.scene")
    rc = cli.main(["plan", "--random-tiny", "--source", "sim", "--scene-seed", "1", "--steps", "2"])
    text = capsys.readouterr().out
    assert rc == 0 and "InstructScene-Sim scene" in text and "sim expert future" in text and "RANDOM" in text
