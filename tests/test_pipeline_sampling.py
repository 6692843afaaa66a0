"""Planning defaults stored in a pipeline folder (``sampling`` in model_index.json) and the consensus (medoid)
choice among N plans: hand-computed choices, saved vs reloaded, stored vs explicit settings, bad values."""

import json

import numpy as np
import pytest
import torch
from diffusers import FlowMatchEulerDiscreteScheduler
from helpers import INSTRUCTIONS, frames, tiny_model, tiny_tokenizer, tiny_vae

from vega_hf.pipelines.vega.guidance import medoid_index
from vega_hf.pipelines.vega.input_checks import PAPER_SAMPLING
from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline

TUNED = {"num_inference_steps": 4, "text_guidance_scale": 2.0, "num_trajectories": 3, "select": "medoid"}


@pytest.fixture(scope="module")
def tok():
    return tiny_tokenizer()


def make_pipe(tok, sampling=None):
    pipe = VegaPipeline(tiny_model(seed=0), tiny_vae(), FlowMatchEulerDiscreteScheduler(shift=3.0), tok,
                        sampling=sampling)
    pipe.set_progress_bar_config(disable=True)
    return pipe


def test_medoid_against_hand_computed_choices():
    line = lambda dy: np.stack([np.arange(1, 9.0), np.full(8, dy), np.zeros(8)], -1)  # noqa: E731
    # Lateral offsets 0, 0.2, 0.3, 0.4 and 5 m: summed distances 5.9, 5.3, 5.2, 5.3, 19.1 -> plan 2 (the plan
    # nearest to the mean offset, 1.18 m, would be plan 3).
    plans = np.stack([line(0.0), line(0.2), line(0.3), line(0.4), line(5.0)])
    assert medoid_index(plans) == 2
    # Mean over waypoints, not the end point only: plan 0 follows plan 1 but for its last step (sums 1.75, 1.5,
    # 2.25 -> plan 1; by end points alone, 7, 5, 4 -> plan 2).
    bent = np.stack([line(0.0), line(0.0), line(1.0)])
    bent[0, -1, 1] = 4.0
    assert medoid_index(bent) == 1
    assert medoid_index(np.stack([line(1.0), line(-1.0)])) == 0  # a tie: the first
    assert medoid_index(line(0.0)[None]) == 0
    with pytest.raises(ValueError, match="plans"):
        medoid_index(line(0.0))


def test_stored_defaults_survive_save_and_reload_and_equal_explicit_settings(tok, tmp_path):
    pipe = make_pipe(tok, sampling=TUNED)
    pipe.save_pretrained(tmp_path)
    assert json.loads((tmp_path / "model_index.json").read_text())["sampling"] == TUNED
    loaded = VegaPipeline.from_pretrained(tmp_path)
    loaded.set_progress_bar_config(disable=True)
    assert loaded.sampling_defaults == {**PAPER_SAMPLING, **TUNED}
    scene = frames(1)
    run = lambda p, **kw: p(scene, INSTRUCTIONS[1], generator=torch.Generator().manual_seed(3), **kw)  # noqa: E731
    stored = run(loaded)
    explicit = run(make_pipe(tok), **TUNED)
    assert stored.trajectories.shape == (1, 3, 8, 3)
    np.testing.assert_allclose(stored.trajectories, explicit.trajectories, atol=1e-5)
    assert stored.selected_index.tolist() == explicit.selected_index.tolist() == [medoid_index(stored.trajectories[0])]
    # A call's own settings win over the folder's; without a folder setting the paper's apply.
    one = run(loaded, num_trajectories=1, text_guidance_scale=4.0, num_inference_steps=20)
    paper = run(make_pipe(tok))
    assert one.trajectories.shape == paper.trajectories.shape == (1, 1, 8, 3)
    np.testing.assert_allclose(one.trajectories, paper.trajectories, atol=1e-5)
    assert np.abs(stored.trajectories[0, 0] - paper.trajectories[0, 0]).max() > 1e-3


def test_medoid_choice_is_the_plan_the_future_image_follows(tok):
    pipe = make_pipe(tok, sampling={"num_trajectories": 3, "select": "medoid", "num_inference_steps": 3})
    common = dict(generate_future_image=True, future_num_inference_steps=2, output_type="latent",
                  future_image_latents=torch.randn(1, 16, 4, 8, generator=torch.Generator().manual_seed(4)),
                  latents=torch.randn(1, 3, 8, 3, generator=torch.Generator().manual_seed(5)))
    out = pipe(frames(2), INSTRUCTIONS[6], **common)
    k = int(out.selected_index[0])
    by_hand = pipe(frames(2), INSTRUCTIONS[6], select=lambda scene, plans: k, **common)
    assert k == medoid_index(out.trajectories[0])
    torch.testing.assert_close(out.future_images, by_hand.future_images)


@pytest.mark.parametrize("sampling, match", [
    ({"guidance": 2.0}, r"sampling: unknown keys \['guidance'\]"),
    ({"num_trajectories": 0}, "num_trajectories"),
    ({"text_guidance_scale": 0.5}, r"sampling\['text_guidance_scale'\]"),
    ({"select": "pdm"}, r"sampling\['select'\]"),
    ([("select", "medoid")], "sampling: expected a dict"),
])
def test_bad_stored_defaults_raise_naming_them(tok, sampling, match):
    with pytest.raises(ValueError, match=match):
        make_pipe(tok, sampling=sampling)


def test_bad_select_name_in_a_call(tok):
    with pytest.raises(ValueError, match="select: expected a callable"):
        make_pipe(tok)(frames(1), INSTRUCTIONS[0], select="best")
