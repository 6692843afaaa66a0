"""The Gradio demo's planner with uploaded frames and no past poses: a model trained with droppable past actions
plans from frames and instruction alone (speed labels then unknown); one that needs them says so."""

import numpy as np
import pytest
from helpers import tiny_pipeline, tiny_tokenizer
from PIL import Image

from vega_hf.serve.core import DemoInputError, upload_scene
from vega_hf.serve.planner import DemoPlanner

POSES = "-15 0 0 -10 0 0 -5 0 0 0 0 0"


@pytest.fixture(scope="module")
def uploads(tmp_path_factory):
    folder = tmp_path_factory.mktemp("frames")
    paths = [folder / f"t{k}.png" for k in range(4)]
    for k, p in enumerate(paths):
        Image.new("RGB", (96, 54), (80 + 30 * k, 120, 90)).save(p)
    return [str(p) for p in paths]


def planner_for(tmp_path, **overrides) -> DemoPlanner:
    folder = tmp_path / "pipe"
    tiny_pipeline(tiny_tokenizer(), history_actions="interleave", **overrides).save_pretrained(str(folder))
    return DemoPlanner(str(folder), device="cpu")


def test_a_droppable_model_plans_an_upload_without_past_poses(tmp_path, uploads):
    planner = planner_for(tmp_path, past_actions_droppable=True)
    blank = upload_scene(uploads, "  ")
    assert blank.history_poses is None and blank.velocity is None and "no past poses" in blank.description
    kw = {"steps": 3, "num_trajectories": 1, "seed": 0, "future_image": False}
    (alone,) = planner.plan(blank, ["Turn left."], **kw)
    assert alone.plans.shape == (1, 8, 3) and np.isfinite(alone.plans).all()
    assert alone.labels["speed"] == "unknown (no past poses)"  # relative to a current speed nobody gave
    (given,) = planner.plan(upload_scene(uploads, POSES), ["Turn left."], **kw)
    assert given.labels["speed"] != "unknown (no past poses)"
    assert not np.array_equal(given.plans, alone.plans)  # the typed past poses reach the model


def test_a_model_that_needs_past_poses_refuses_a_blank_upload(tmp_path, uploads):
    planner = planner_for(tmp_path)
    with pytest.raises(DemoInputError, match="reads the ego's past motion"):
        planner.plan(upload_scene(uploads, ""), ["Turn left."], steps=3, num_trajectories=1, future_image=False)
