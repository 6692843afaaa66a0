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
    # The recipe's choices (recipes/configs/sim_vega_droppable.yaml): past actions interleaved and droppable,
    # mean action prior, companded dx, the release's conventions.
    c = model.config
    assert c.history_actions == "interleave" and c.past_actions_droppable and c.action_prior == "mean"
    assert c.action_dx_knee == 2.0 and c.action_marker_expert == "und" and c.image_resample == "pil_bicubic"
    assert index["sampling"] == {"num_trajectories": 9, "select": "medoid", "text_guidance_scale": 2.0}
    assert all(p.suffix != ".bin" for p in ASSET.rglob("*"))  # weights only as safetensors


def held_out_scene(offset: int = 40):
    from vega_hf.sim.dataset import TEST_SEED_START

    return demo.pick_scenes(1, TEST_SEED_START + offset)[0]


def test_the_missions_call_plans_from_frames_and_instruction_alone():
    """`pipe(frames, instruction)` with no other argument, on the embedded folder (issue 20)."""
    import torch

    from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline

    pipe = VegaPipeline.from_pretrained(str(ASSET))
    pipe.set_progress_bar_config(disable=True)
    scene = held_out_scene()
    frames = list(demo.scene_requests(scene, 2)[0]["history_images"])
    torch.manual_seed(0)
    out = pipe(frames, "Slow down and stop.")
    n = pipe.sampling_defaults["num_trajectories"]
    traj = np.asarray(out.trajectories)
    assert traj.shape == (1, n, 8, 3) and np.isfinite(traj).all() and 0 <= int(out.selected_index[0]) < n
    speed = float(np.hypot(*scene.ego_velocity))
    plan = traj[0, int(out.selected_index[0])]
    assert 0 <= plan[-1, 0] <= 4.0 * speed + 2.0  # ahead of the car and no farther than its speed allows


def follow_rates(pipe, scenes, past_actions: bool):
    """Fractions of the scenes' instructed plans that do what was asked, with the instruction and with the
    default instruction in its place (one batched call per scene), and their mean PDMS."""
    from vega_hf.data.instructions import DEFAULT_INSTRUCTION

    args = argparse.Namespace(steps=10, image_steps=2, no_future_image=True, seed=0)
    asked, blind = [], []
    for scene in scenes:
        requests = [r for r in demo.scene_requests(scene, 4) if r["instruction_source"] != "default"]
        controls = [dict(r, instruction=DEFAULT_INSTRUCTION) for r in requests]  # same intent, nothing asked
        plans, _ = demo.plan_scene(pipe, scene, requests + controls, args, past_actions=past_actions)
        rows = demo.score_requests(scene, requests + controls, plans)
        asked, blind = asked + rows[: len(requests)], blind + rows[len(requests):]
    follows, follows_blind = (float(np.mean([r["follows"] for r in rows])) for rows in (asked, blind))
    return len(asked), follows, follows_blind, float(np.mean([r["pdms"] for r in asked]))


@pytest.mark.parametrize("past_actions", [True, False], ids=["with_past_actions", "frames_and_instruction"])
def test_embedded_model_follows_instructions_on_held_out_scenes(past_actions):
    """The claim is that the instruction changes the plan: the same scenes and intents planned with the
    instruction and with the default instruction in its place, with and without the past ego actions."""
    from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline
    from vega_hf.sim.dataset import TEST_SEED_START

    pipe = VegaPipeline.from_pretrained(str(ASSET))
    pipe.set_progress_bar_config(disable=True)
    scenes = demo.pick_scenes(6, TEST_SEED_START + 40)  # not the scenes the README's demo shows
    n, follows, follows_blind, pdms = follow_rates(pipe, scenes, past_actions)
    # Measured (folder defaults: 9 plans, medoid, text guidance 2; one thread; sim data 1.1.0; the model of
    # 2026-12-17): with past actions 17 of 18 instructed plans do what was asked (0.94), 4 of 18 with the default
    # instruction (0.22), mean PDMS 0.95; from frames and instruction alone 16 of 18 (0.89), 9 of 18 (0.50),
    # PDMS 0.87. The bounds leave about 3 plans of slack on each count and 0.07 on the PDMS.
    min_follows, min_gain, min_pdms = (0.75, 0.5, 0.88) if past_actions else (0.7, 0.2, 0.8)
    assert n == 18 and follows >= min_follows and follows - follows_blind >= min_gain and pdms >= min_pdms, (
        follows, follows_blind, pdms)


# ------------------------------------------------------------------------------------------ bit-identical plans
# tests/fixtures/embedded_plans.json was recorded from the shipped weights (the model of 2026-12-17, trained by
# recipes/configs/sim_vega_droppable.yaml) by `PYTHONPATH=src python tests/test_embedded_model.py`
# (record_embedded_plans), one torch thread: a change of the pipeline code that moves any bit of these plans,
# with or without past actions, or of the future image fails here. (The earlier embedded model's recording
# against vega-hf 0.1, embedded_plans_v0_1.json, went with its weights; the 0.1 conventions it checked are
# tested on tiny models in test_release_conventions.py.)
FIXTURE = Path(__file__).parent / "fixtures" / "embedded_plans.json"
CALL = {"scene_seed_offset": 40, "instructions": 2, "steps": 6, "num_trajectories": 2, "seed": 0,
        "future_steps": 3}


def embedded_call(pipe) -> dict:
    """The exact recorded call: one held-out sim scene, 2 instructions, 6 action steps, 2 plans each, seed 0,
    with the scene's past actions and without; then a 3-step future image (latents) with only the cond context
    (future guidance scales 1)."""
    import torch

    from vega_hf.eval.baselines import pipeline_past_actions

    scene = held_out_scene(CALL["scene_seed_offset"])
    requests = demo.scene_requests(scene, CALL["instructions"])
    history = list(requests[0]["history_images"])
    kwargs = dict(images=[history] * len(requests), instruction=[r["instruction"] for r in requests],
                  num_inference_steps=CALL["steps"], num_trajectories=CALL["num_trajectories"],
                  past_actions=pipeline_past_actions(pipe, requests), select=None)
    out = pipe(**kwargs, generator=torch.Generator().manual_seed(CALL["seed"]), output_type="np")
    alone = pipe(**dict(kwargs, past_actions=None), generator=torch.Generator().manual_seed(CALL["seed"]),
                 output_type="np")
    img = pipe(**kwargs, generator=torch.Generator().manual_seed(CALL["seed"]), output_type="latent",
               generate_future_image=True, future_num_inference_steps=CALL["future_steps"],
               future_text_guidance_scale=1.0, future_image_guidance_scale=1.0, future_action_guidance_scale=1.0)
    return {"call": CALL, "instructions": kwargs["instruction"],
            "actions": np.asarray(out.actions, dtype=np.float64).tolist(),
            "trajectories": np.asarray(out.trajectories, dtype=np.float64).tolist(),
            "trajectories_without_past_actions": np.asarray(alone.trajectories, dtype=np.float64).tolist(),
            "future_image_latents": img.future_images.double().numpy().tolist()}


def test_embedded_pipeline_plans_bit_identically_to_its_recording():
    from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline

    pipe = VegaPipeline.from_pretrained(str(ASSET))
    pipe.set_progress_bar_config(disable=True)
    got, want = embedded_call(pipe), json.loads(FIXTURE.read_text())
    assert got["instructions"] == want["instructions"]
    for key in ("actions", "trajectories", "trajectories_without_past_actions", "future_image_latents"):
        assert np.array_equal(np.asarray(got[key]), np.asarray(want[key])), key  # bit-identical, not close
    assert not np.array_equal(np.asarray(got["trajectories"]), np.asarray(got["trajectories_without_past_actions"]))


def record_embedded_plans() -> None:
    import torch

    from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline

    torch.set_num_threads(1)
    pipe = VegaPipeline.from_pretrained(str(ASSET))
    pipe.set_progress_bar_config(disable=True)
    FIXTURE.write_text(json.dumps(embedded_call(pipe)) + "\n")


if __name__ == "__main__":
    record_embedded_plans()
