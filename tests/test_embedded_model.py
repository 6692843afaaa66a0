"""The embedded vega-sim pipeline (src/vega_hf/assets/vega-sim, built by recipes/train_sim.sh) loads cleanly
and still follows instructions on held-out sim scenes: a regression test for the shipped weights."""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path
from unittest import mock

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


@pytest.fixture(scope="module")
def pipe():
    """The embedded pipeline, loaded once for the file's tests (a call leaves no state behind: the recording
    test below plans bit-identically after the others)."""
    from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline

    pipe = VegaPipeline.from_pretrained(str(ASSET))
    pipe.set_progress_bar_config(disable=True)
    return pipe


@functools.lru_cache(maxsize=None)
def held_out_requests(num_scenes: int) -> tuple:
    """((scene, requests), ...) of the first ``num_scenes`` held-out scenes with >= 3 intents from test seed
    +40 on (not the scenes the README's demo shows), built once per process for every test that plans them:
    the scene's instructed rows (``demo.scene_requests``, up to 3) without its default-instruction row.

    The rows' expert future frames are not rendered (nothing here reads them; ~90 % of a scene's rendering):
    planning reads the history frames, the past poses and the instruction, scoring the poses, labels, intent."""
    from vega_hf.sim.dataset import TEST_SEED_START

    out = []
    for scene in demo.pick_scenes(num_scenes, TEST_SEED_START + 40):
        with mock.patch.object(scene, "render_future", return_value=[]):
            requests = demo.scene_requests(scene, 4)
        out.append((scene, [r for r in requests if r["instruction_source"] != "default"]))
    return tuple(out)


def test_the_missions_call_plans_from_frames_and_instruction_alone(pipe):
    """`pipe(frames, instruction)` with no other argument, on the embedded folder (issue 20)."""
    import torch

    scene, requests = held_out_requests(FAST_SCENES)[0]  # the scene held_out_scene() gives
    frames = list(requests[0]["history_images"])
    torch.manual_seed(0)
    out = pipe(frames, "Slow down and stop.")
    n = pipe.sampling_defaults["num_trajectories"]
    traj = np.asarray(out.trajectories)
    assert traj.shape == (1, n, 8, 3) and np.isfinite(traj).all() and 0 <= int(out.selected_index[0]) < n
    speed = float(np.hypot(*scene.ego_velocity))
    plan = traj[0, int(out.selected_index[0])]
    assert 0 <= plan[-1, 0] <= 4.0 * speed + 2.0  # ahead of the car and no farther than its speed allows


def follow_rates(pipe, scene_requests, past_actions: bool):
    """Fractions of the scenes' instructed plans that do what was asked, with the instruction and with the
    default instruction in its place (one batched call per scene), and their mean PDMS."""
    from vega_hf.data.instructions import DEFAULT_INSTRUCTION

    args = argparse.Namespace(steps=10, image_steps=2, no_future_image=True, seed=0)
    asked, blind = [], []
    for scene, requests in scene_requests:
        controls = [dict(r, instruction=DEFAULT_INSTRUCTION) for r in requests]  # same intent, nothing asked
        plans, _ = demo.plan_scene(pipe, scene, requests + controls, args, past_actions=past_actions)
        rows = demo.score_requests(scene, requests + controls, plans)
        asked, blind = asked + rows[: len(requests)], blind + rows[len(requests):]
    follows, follows_blind = (float(np.mean([r["follows"] for r in rows])) for rows in (asked, blind))
    return len(asked), follows, follows_blind, float(np.mean([r["pdms"] for r in asked]))


PAST = pytest.mark.parametrize("past_actions", [True, False], ids=["with_past_actions", "frames_and_instruction"])
FAST_SCENES, SLOW_SCENES = 3, 6


@PAST
def test_embedded_model_follows_instructions_on_held_out_scenes(pipe, past_actions):
    """The claim is that the instruction changes the plan: the same scenes and intents planned with the
    instruction and with the default instruction in its place, with and without the past ego actions.

    The default run plans the first 3 of the 6 scenes of the slow test below (same calls, same plans: one
    call per scene, the generator seeded per call)."""
    n, follows, follows_blind, pdms = follow_rates(pipe, held_out_requests(FAST_SCENES), past_actions)
    # Measured on these 3 scenes (folder defaults: 9 plans, medoid, text guidance 2; one thread; sim data 1.1.0;
    # the model of 2026-12-17): with past actions 8 of 9 instructed plans do what was asked (0.89), 2 of 9 with
    # the default instruction (0.22), mean PDMS 0.969; from frames and instruction alone 8 of 9 (0.89), 5 of 9
    # (0.56), PDMS 0.911. The bounds leave 2 plans of slack on the follow counts, 3 (with past actions) and 2
    # (frames alone: the gain must stay positive, >= 1 plan) on the gain, and 0.07 on the PDMS.
    min_follows, min_gain, min_pdms = (0.66, 0.3, 0.9) if past_actions else (0.66, 0.1, 0.84)
    assert n == 3 * FAST_SCENES and follows >= min_follows and follows - follows_blind >= min_gain, (
        follows, follows_blind, pdms)
    assert pdms >= min_pdms, (follows, follows_blind, pdms)


@pytest.mark.slow
@PAST
def test_embedded_model_follows_instructions_on_6_held_out_scenes(pipe, past_actions):
    """The same claim on 6 scenes (the 3-scene test above covers it by default)."""
    n, follows, follows_blind, pdms = follow_rates(pipe, held_out_requests(SLOW_SCENES), past_actions)
    # Measured (folder defaults: 9 plans, medoid, text guidance 2; one thread; sim data 1.1.0; the model of
    # 2026-12-17): with past actions 17 of 18 instructed plans do what was asked (0.94), 4 of 18 with the default
    # instruction (0.22), mean PDMS 0.95; from frames and instruction alone 16 of 18 (0.89), 9 of 18 (0.50),
    # PDMS 0.87. The bounds leave about 3 plans of slack on each count and 0.07 on the PDMS.
    min_follows, min_gain, min_pdms = (0.75, 0.5, 0.88) if past_actions else (0.7, 0.2, 0.8)
    assert n == 3 * SLOW_SCENES and follows >= min_follows and follows - follows_blind >= min_gain, (
        follows, follows_blind, pdms)
    assert pdms >= min_pdms, (follows, follows_blind, pdms)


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


def test_embedded_pipeline_plans_bit_identically_to_its_recording(pipe):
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
