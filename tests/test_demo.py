"""``vega-hf demo`` end to end on a tiny random pipeline (the embedded model is exercised by the README run)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch
from PIL import Image

from vega_hf.commands import demo
from vega_hf.sim.camera import Camera
from vega_hf.sim.config import SimConfig
from vega_hf.utils.visualisation import project_plan

from helpers import tiny_model, tiny_tokenizer, tiny_vae


@pytest.fixture(scope="module")
def tiny_pipeline(tmp_path_factory):
    from diffusers import FlowMatchEulerDiscreteScheduler

    from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline

    path = tmp_path_factory.mktemp("pipe") / "tiny"
    VegaPipeline(model=tiny_model(), vae=tiny_vae(), scheduler=FlowMatchEulerDiscreteScheduler(shift=3.0),
                 tokenizer=tiny_tokenizer()).save_pretrained(str(path))
    return path


def test_project_plan_hits_the_image_centre_column_straight_ahead():
    cam = Camera.from_config(SimConfig())
    plan = np.stack([np.arange(1, 9) * 2.0, np.zeros(8), np.zeros(8)], -1)  # 16 m straight ahead
    uv = project_plan(cam, plan)
    w, h = cam.image_size
    assert np.allclose(uv[:, 0], w / 2, atol=1e-6)  # camera on the centre line, looking forward
    assert np.all(np.diff(uv[:, 1]) < 0) and uv[-1, 1] > cam.horizon_row()  # farther = higher, below horizon
    left = project_plan(cam, np.stack([np.full(8, 10.0), np.full(8, 2.0), np.zeros(8)], -1))
    assert np.all(left[:, 0] < w / 2)  # +y (left) projects to the left half


def test_demo_prints_table_and_writes_png(tiny_pipeline, tmp_path, capsys):
    out = tmp_path / "demo.png"
    args = argparse.Namespace(pipeline=str(tiny_pipeline), scenes=1, first_seed=None, instructions=3, steps=2,
                              image_steps=2, no_future_image=False, seed=0, out=str(out))
    torch.set_num_threads(1)
    from vega_hf.commands.cli import library_progress_bars, pipeline_loading_bar

    library_progress_bars(False)  # what `vega-hf demo` switches before calling main (this test calls it directly)
    pipeline_loading_bar(False)
    assert demo.main(args) == 0
    captured = capsys.readouterr()
    text = captured.out
    assert "it/s]" not in captured.err and "s/it]" not in captured.err  # no per-step bars without --verbose
    assert "| scene | instruction | intent |" in text and text.count("| 100000") == 3 and "PDMS" in text
    assert "Drive smoothly and safely according to the observations." in text
    # The column and the summary say what they compare; the default instruction is not judged.
    assert demo.ASKED_HEADER in text and "– (asks nothing)" in text and "instructed plans do what was asked" in text
    img = Image.open(out)
    assert img.size[0] > 300 and img.size[1] > 200


def test_demo_refuses_a_folder_without_pipeline(tmp_path):
    args = argparse.Namespace(pipeline=str(tmp_path), scenes=1, first_seed=None, instructions=2, steps=2,
                              image_steps=2, no_future_image=True, seed=0, out=str(tmp_path / "x.png"))
    with pytest.raises(ValueError, match="--pipeline"):
        demo.main(args)


def test_does_what_was_asked_compares_the_plan_with_the_instruction_not_the_intent_alone():
    """Issue 20's example: a keep_lane row whose rule-based text says "Make a right turn and slow down." A plan that
    slows down straight ahead satisfies keep_lane (it only promises no lane change) but not the instruction."""
    asked = {"speed": "decelerate", "turn": "right", "lane_change": "none"}
    straight = {"speed": "decelerate", "turn": "straight", "lane_change": "none"}
    rule = {"instruction_source": "rule_based", "intent": "keep_lane", "labels": asked}
    assert demo.does_what_was_asked(rule, straight) is False
    assert demo.does_what_was_asked(rule, dict(asked)) is True
    sim = {"instruction_source": "sim", "intent": "turn_right", "labels": asked}
    assert demo.does_what_was_asked(sim, straight) is False
    assert demo.does_what_was_asked(sim, {"speed": "accelerate", "turn": "right", "lane_change": "none"}) is True
    assert demo.does_what_was_asked({"instruction_source": "default", "intent": "keep_lane", "labels": asked},
                                    straight) is None
    rows = [{"seed": 1, "instruction": "x", "intent": "keep_lane", "did": "", "follows": f, "pdms": 1.0}
            for f in (True, False, None)]
    assert "1 of 2 instructed plans do what was asked" in demo.summary_line(rows, 1)
