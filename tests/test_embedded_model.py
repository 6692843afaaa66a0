"""The embedded vega-sim pipeline (src/vega_hf/assets/vega-sim, built by recipes/train_sim.sh) loads cleanly
and still follows instructions on held-out sim scenes: a regression test for the shipped weights."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from vega_hf.commands import demo

ASSET = demo.embedded_pipeline_path()
pytestmark = pytest.mark.skipif(not (ASSET / "model_index.json").is_file(),
                                reason="no embedded pipeline (run recipes/train_sim.sh)")


def test_embedded_folder_is_complete_and_loads_without_missing_keys():
    from vega_hf import VegaModel

    index = json.loads((ASSET / "model_index.json").read_text())
    assert {"model", "vae", "scheduler", "tokenizer"} <= set(index)
    model, info = VegaModel.from_pretrained(str(ASSET / "model"), output_loading_info=True)
    assert not info["missing_keys"] and not info["unexpected_keys"]
    # The recipe's choices (recipes/configs/sim_vega.yaml).
    assert model.config.history_actions == "interleave" and model.config.action_prior == "constant_velocity"
    assert model.config.action_dx_knee == 2.0
    assert index["sampling"] == {"num_trajectories": 9, "select": "medoid", "text_guidance_scale": 2.0}
    assert all(p.suffix != ".bin" for p in ASSET.rglob("*"))  # weights only as safetensors


def test_embedded_model_follows_instructions_on_held_out_scenes():
    """The claim is that the instruction changes the plan: the same scenes and intents planned with the
    instruction and with the default instruction in its place (one batched call per scene)."""
    from vega_hf.data.instructions import DEFAULT_INSTRUCTION
    from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline
    from vega_hf.sim.dataset import TEST_SEED_START

    pipe = VegaPipeline.from_pretrained(str(ASSET))
    pipe.set_progress_bar_config(disable=True)
    args = argparse.Namespace(steps=10, image_steps=2, no_future_image=True, seed=0)
    asked, blind = [], []
    for scene in demo.pick_scenes(6, TEST_SEED_START + 40):  # not the scenes the README's demo shows
        requests = [r for r in demo.scene_requests(scene, 4) if r["instruction_source"] != "default"]
        controls = [dict(r, instruction=DEFAULT_INSTRUCTION) for r in requests]  # same intent, nothing asked
        plans, _ = demo.plan_scene(pipe, scene, requests + controls, args)
        rows = demo.score_requests(scene, requests + controls, plans)
        asked, blind = asked + rows[: len(requests)], blind + rows[len(requests):]
    follows, follows_blind = (np.mean([r["follows"] for r in rows]) for rows in (asked, blind))
    pdms = np.mean([r["pdms"] for r in asked])
    # Measured (folder defaults: 9 plans, medoid, text guidance 2; one thread; sim data 1.1.0, whose
    # instructions are read off the 4 s the plan covers): 15 of 18 instructed plans do what the intent asks
    # (0.83), 6 of 18 with the default instruction (0.33), mean PDMS 0.97. On sim data 1.0 (5 s labels) it was
    # 14 vs 5 of 18, the same with 20 and with 10 action steps (10 here: the claim is about the instruction,
    # not the step count). The bounds leave 3+ plans of slack on each figure.
    assert len(asked) == 18 and follows >= 0.6 and follows - follows_blind >= 0.3 and pdms >= 0.85, (
        follows, follows_blind, pdms, asked)


# ------------------------------------------------------------------------------------------ bit-identical plans
# tests/fixtures/embedded_plans_v0_1.json was recorded with vega-hf 0.1 (before issue 16 made the release's
# conventions the defaults; git 909dd65) by `PYTHONPATH=src python tests/test_embedded_model.py`
# (record_embedded_plans), one torch thread. The embedded folder's config records the 0.1 conventions (markers
# on act, antialiased float resize, ViT from the full frame, stripped prompt), so it must plan bit-identically.
FIXTURE = Path(__file__).parent / "fixtures" / "embedded_plans_v0_1.json"
CALL = {"scene_seed_offset": 40, "instructions": 2, "steps": 6, "num_trajectories": 2, "seed": 0,
        "future_steps": 3}


def embedded_call(pipe) -> dict:
    """The exact recorded call: one held-out sim scene, 2 instructions, 6 action steps, 2 plans each, seed 0;
    then a 3-step future image (latents) with only the cond context (future guidance scales 1)."""
    import torch

    from vega_hf.eval.baselines import pipeline_past_actions
    from vega_hf.sim.dataset import TEST_SEED_START

    scene = demo.pick_scenes(1, TEST_SEED_START + CALL["scene_seed_offset"])[0]
    requests = demo.scene_requests(scene, CALL["instructions"])
    history = list(requests[0]["history_images"])
    kwargs = dict(images=[history] * len(requests), instruction=[r["instruction"] for r in requests],
                  num_inference_steps=CALL["steps"], num_trajectories=CALL["num_trajectories"],
                  past_actions=pipeline_past_actions(pipe, requests), select=None)
    out = pipe(**kwargs, generator=torch.Generator().manual_seed(CALL["seed"]), output_type="np")
    img = pipe(**kwargs, generator=torch.Generator().manual_seed(CALL["seed"]), output_type="latent",
               generate_future_image=True, future_num_inference_steps=CALL["future_steps"],
               future_text_guidance_scale=1.0, future_image_guidance_scale=1.0, future_action_guidance_scale=1.0)
    return {"call": CALL, "instructions": kwargs["instruction"],
            "actions": np.asarray(out.actions, dtype=np.float64).tolist(),
            "trajectories": np.asarray(out.trajectories, dtype=np.float64).tolist(),
            "future_image_latents": img.future_images.double().numpy().tolist()}


def test_embedded_pipeline_plans_bit_identically_to_v0_1():
    from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline

    pipe = VegaPipeline.from_pretrained(str(ASSET))
    pipe.set_progress_bar_config(disable=True)
    assert pipe.model.config.action_marker_expert == "act"  # the 0.1 conventions, recorded in its config
    got, want = embedded_call(pipe), json.loads(FIXTURE.read_text())
    assert got["instructions"] == want["instructions"]
    for key in ("actions", "trajectories", "future_image_latents"):
        assert np.array_equal(np.asarray(got[key]), np.asarray(want[key])), key  # bit-identical, not close


def record_embedded_plans() -> None:
    import torch

    from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline

    torch.set_num_threads(1)
    pipe = VegaPipeline.from_pretrained(str(ASSET))
    pipe.set_progress_bar_config(disable=True)
    FIXTURE.write_text(json.dumps(embedded_call(pipe)) + "\n")


if __name__ == "__main__":
    record_embedded_plans()
