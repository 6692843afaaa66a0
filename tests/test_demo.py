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
    assert demo.main(args) == 0
    captured = capsys.readouterr()
    text = captured.out
    assert "it/s]" not in captured.err and "s/it]" not in captured.err  # no per-step bars without --verbose
    assert "| scene | instruction | intent |" in text and text.count("| 100000") == 3 and "PDMS" in text
    assert "Drive smoothly and safely according to the observations." in text
    img = Image.open(out)
    assert img.size[0] > 300 and img.size[1] > 200


def test_demo_refuses_a_folder_without_pipeline(tmp_path):
    args = argparse.Namespace(pipeline=str(tmp_path), scenes=1, first_seed=None, instructions=2, steps=2,
                              image_steps=2, no_future_image=True, seed=0, out=str(tmp_path / "x.png"))
    with pytest.raises(ValueError, match="--pipeline"):
        demo.main(args)
