"""The pipeline samples with its own scheduler (swappable, as in diffusers pipelines), and the diffusers
step-end callback / interrupt conventions: what the callback sees, what it may replace, where it stops."""

import pytest
import torch
from diffusers import FlowMatchEulerDiscreteScheduler
from helpers import INSTRUCTIONS, frames, tiny_pipeline, tiny_tokenizer

from vega_hf.pipelines.vega.scheduling import retrieve_timesteps


@pytest.fixture(scope="module")
def pipe():
    return tiny_pipeline(tiny_tokenizer())


def paper_grid(n, shift):
    t = torch.linspace(1, 0, n, dtype=torch.float64)
    return shift * t / (1 + (shift - 1) * t)


def plan(pipe, **kw):
    kw.setdefault("num_inference_steps", 5)
    kw.setdefault("output_type", "pt")
    return pipe(frames(), INSTRUCTIONS[1], generator=torch.Generator().manual_seed(3), **kw)


class Recorder:
    def __init__(self, stop_at=None, replace=None):
        self.steps, self.timesteps, self.tensors, self.stop_at, self.replace = [], [], [], stop_at, replace

    def __call__(self, pipe, step, timestep, tensors):
        self.steps.append(step)
        self.timesteps.append(float(timestep))
        self.tensors.append({k: v.clone() for k, v in tensors.items()})
        if step == self.stop_at:
            pipe._interrupt = True
        return self.replace(step, tensors) if self.replace else tensors


def test_default_scheduler_gives_the_papers_shifted_grid():
    for sched in (FlowMatchEulerDiscreteScheduler(shift=1.0),  # the call's shift is set on it
                  FlowMatchEulerDiscreteScheduler(use_dynamic_shifting=True),  # mu = log(shift)
                  FlowMatchEulerDiscreteScheduler(use_dynamic_shifting=True, time_shift_type="linear")):
        retrieve_timesteps(sched, 20, 3.0)
        torch.testing.assert_close(sched.sigmas.double(), paper_grid(20, 3.0), atol=1e-6, rtol=0)
    assert float(sched.sigmas[1]) == pytest.approx(3 * (18 / 19) / (1 + 2 * (18 / 19)), abs=1e-6)


def test_swapping_the_scheduler_changes_the_grid_and_swapping_back_restores_the_plan(pipe):
    base_sched = pipe.scheduler
    rec = Recorder()
    ref = plan(pipe, callback_on_step_end=rec)
    assert len(rec.steps) == 4 and pipe.num_timesteps == 4
    torch.testing.assert_close(torch.tensor(rec.timesteps, dtype=torch.float64) / 1000, paper_grid(5, 3.0)[:-1],
                               atol=1e-5, rtol=0)
    try:
        pipe.scheduler = FlowMatchEulerDiscreteScheduler.from_config(base_sched.config, shift_terminal=0.3)
        swapped_rec = Recorder()
        swapped = plan(pipe, callback_on_step_end=swapped_rec)
        assert max(abs(a - b) for a, b in zip(rec.timesteps, swapped_rec.timesteps)) > 10  # another grid
        assert (swapped.actions - ref.actions).abs().max() > 1e-6  # and so another plan (a random tiny model
        # is nearly linear in t, so the change is small, but with the same grid the plan is bit-identical: below)
        pipe.scheduler = FlowMatchEulerDiscreteScheduler.from_config(base_sched.config)  # same config, new object
        torch.testing.assert_close(plan(pipe).actions, ref.actions, atol=0, rtol=0)
    finally:
        pipe.scheduler = base_sched


def test_call_shift_overrides_and_none_takes_the_schedulers_shift(pipe):
    assert pipe.sampling_defaults["timestep_shift"] == 3.0
    rec1, rec3 = Recorder(), Recorder()
    plan(pipe, timestep_shift=1.0, callback_on_step_end=rec1)
    plan(pipe, callback_on_step_end=rec3)  # back to the scheduler's configured shift, not the last call's
    torch.testing.assert_close(torch.tensor(rec1.timesteps, dtype=torch.float64) / 1000, paper_grid(5, 1.0)[:-1],
                               atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.tensor(rec3.timesteps, dtype=torch.float64) / 1000, paper_grid(5, 3.0)[:-1],
                               atol=1e-5, rtol=0)


def test_callback_sees_every_action_step_and_its_latents_replace_the_plan(pipe):
    ref = plan(pipe, num_trajectories=2)
    rec = Recorder()
    out = plan(pipe, num_trajectories=2, callback_on_step_end=rec)
    torch.testing.assert_close(out.actions, ref.actions, atol=0, rtol=0)  # a read-only callback changes nothing
    assert rec.steps == [0, 1, 2, 3] and all(set(t) == {"latents"} for t in rec.tensors)
    assert rec.tensors[0]["latents"].shape == (1, 2, 8, 3)
    torch.testing.assert_close(rec.tensors[-1]["latents"], out.actions, atol=0, rtol=0)  # the last step's x0
    zeroed = plan(pipe, num_trajectories=2, callback_on_step_end=Recorder(
        replace=lambda step, t: {"latents": torch.zeros_like(t["latents"])} if step == 3 else t))
    assert torch.equal(zeroed.actions, torch.zeros_like(zeroed.actions))
    # Replacing an intermediate step changes what the next steps denoise.
    nudged = plan(pipe, num_trajectories=2, callback_on_step_end=Recorder(
        replace=lambda step, t: {"latents": t["latents"] + 1.0} if step == 1 else t))
    assert (nudged.actions - ref.actions).abs().max() > 1e-3


def test_callback_on_the_future_image_loop(pipe):
    names = ["latents", "future_image_latents"]
    rec = Recorder(replace=lambda step, t: ({"future_image_latents": torch.zeros_like(t["future_image_latents"])}
                                            if "future_image_latents" in t and step == 2 else t))
    out = plan(pipe, num_inference_steps=3, generate_future_image=True, future_num_inference_steps=4,
               output_type="latent", callback_on_step_end=rec, callback_on_step_end_tensor_inputs=names)
    assert rec.steps == [0, 1, 0, 1, 2]  # 2 action steps, then 3 image steps
    assert rec.tensors[2]["future_image_latents"].shape == out.future_images.shape == (1, 16, 4, 8)
    assert torch.equal(out.future_images, torch.zeros_like(out.future_images))


def test_interrupt_stops_denoising_and_skips_the_future_image(pipe):
    rec = Recorder(stop_at=1)
    out = plan(pipe, generate_future_image=True, future_num_inference_steps=3, callback_on_step_end=rec)
    assert rec.steps == [0, 1] and out.future_images is None
    torch.testing.assert_close(out.actions, rec.tensors[-1]["latents"], atol=0, rtol=0)  # the plan as it stood
    assert pipe.interrupt  # until the next call resets it
    assert not torch.equal(out.actions, plan(pipe).actions)
    assert not pipe.interrupt


def test_bad_callbacks_are_refused_by_name(pipe):
    with pytest.raises(ValueError, match="callback_on_step_end_tensor_inputs"):
        plan(pipe, callback_on_step_end=Recorder(), callback_on_step_end_tensor_inputs=["noise"])
    with pytest.raises(ValueError, match="callback_on_step_end: expected a callable"):
        plan(pipe, callback_on_step_end="print")
