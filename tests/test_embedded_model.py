"""The embedded vega-sim pipeline (src/vega_hf/assets/vega-sim, built by recipes/train_sim.sh) loads cleanly
and still follows instructions on held-out sim scenes: a regression test for the shipped weights."""

from __future__ import annotations

import argparse
import json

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
    from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline
    from vega_hf.sim.dataset import TEST_SEED_START

    pipe = VegaPipeline.from_pretrained(str(ASSET))
    pipe.set_progress_bar_config(disable=True)
    args = argparse.Namespace(steps=20, image_steps=2, no_future_image=True, seed=0)
    rows = []
    for scene in demo.pick_scenes(6, TEST_SEED_START + 40):  # not the scenes the README's demo shows
        requests = demo.scene_requests(scene, 4)
        plans, _ = demo.plan_scene(pipe, scene, requests, args)
        rows += demo.score_requests(scene, requests, plans)
    follows = np.mean([r["follows"] for r in rows])
    pdms = np.mean([r["pdms"] for r in rows])
    # Measured with the folder's planning defaults (9 plans, medoid, text guidance 2): 20 of 24 plans follow
    # (0.83; these scenes' intents are mostly lane changes and stops, the hardest), mean PDMS 0.97. With the
    # paper's settings (one plan, guidance 4) it was 23 of 24 and 0.92.
    assert len(rows) == 24 and follows >= 0.8 and pdms >= 0.85, (follows, pdms, rows)
