"""Past ego actions as a droppable condition (issue 20): ``VegaConfig.past_actions_droppable``.

Training drops every past-action block (and the clean action copy) with ``action_dropout_prob``, as the
release's ``act_cond_dropout_prob``; a model with the flag plans without past actions from that same dropped
context, and with them may add the release's past-action guidance stage (``action_guidance_scale``, its
``cfg_act_scale``). Models without the flag (config.json files written before it) refuse both, as before.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from vega_hf.models.vega.action_space import normalise
from vega_hf.models.vega.configuration_vega import VegaConfig
from vega_hf.models.vega.packing import pack
from vega_hf.models.vega.sequence import build_context, build_training_sample, noisy_action_block
from vega_hf.pipelines.vega.input_checks import check_request
from vega_hf.pipelines.vega.prefix_cache import scene_sequences
from vega_hf.testing_utils import synthetic_rows, tiny_overrides
from vega_hf.training.config import load_train_config
from vega_hf.training.loop import TrainingRun

from helpers import INSTRUCTIONS, frames, random_inputs, tiny_pipeline, tiny_tokenizer

DROPPABLE = dict(history_actions="interleave", past_actions_droppable=True)
PAST = np.array([[1.0, 0.01, 0.0], [1.2, 0.0, 0.02], [1.1, -0.02, 0.01]])  # raw deltas (m, m, rad per 0.5 s)
# The config.json of the embedded vega-sim shipped until 2026-12-17 (trained before the flag existed).
OLD_EMBEDDED = Path(__file__).resolve().parent / "fixtures" / "vega_sim_2026_12" / "config.json"


@pytest.fixture(scope="module")
def tok():
    return tiny_tokenizer()


def _noise(b=1, n=2, seed=0):
    return torch.randn(b, n, 8, 3, generator=torch.Generator().manual_seed(seed))


# ----------------------------------------------------------------------------------------- training == inference

@pytest.mark.parametrize("drop_vision", [False, True])
def test_dropped_training_context_is_the_inference_context_without_past_actions(tok, drop_vision):
    # Training with the past actions dropped (p = 1 here) must show the model, token for token, the prefix the
    # pipeline builds for a call without them (and, with vision dropped too, its no-image context).
    config = VegaConfig.tiny(**DROPPABLE, action_dropout_prob=1.0, text_dropout_prob=0.0,
                             vision_dropout_prob=float(drop_vision), prompt_trailing_space=False)
    g = torch.Generator().manual_seed(3)
    inputs = random_inputs(config, g)
    train = pack([build_training_sample(config, tok, instruction=INSTRUCTIONS[2], generator=g, **inputs)], config)
    seqs, _ = scene_sequences(config, tok, latents=inputs["history_latents"], pixels=inputs["history_pixels"],
                              instruction=INSTRUCTIONS[2], past_actions=None, future_index=None, no_image=True)
    infer = pack([seqs[int(drop_vision)]], config)
    n = infer.length
    assert n > 0 and not train.attention_mask[:n, n:].any()  # the prefix never sees what follows it
    for name in ("expert_ids", "position_ids", "sample_ids", "token_noisy"):
        assert torch.equal(getattr(train, name)[:n], getattr(infer, name)), name
    assert torch.equal(train.attention_mask[:n, :n], infer.attention_mask)
    keep = train.text_index < n
    assert torch.equal(train.text_index[keep], infer.text_index) and torch.equal(train.text_ids[keep], infer.text_ids)
    for kind in ("vit", "vae"):
        idx, tokens = getattr(infer, f"{kind}_index"), getattr(infer, f"{kind}_patches" if kind == "vit" else "vae_tokens")
        keep = getattr(train, f"{kind}_index") < n
        ref = getattr(train, f"{kind}_patches" if kind == "vit" else "vae_tokens")[keep]
        assert torch.equal(getattr(train, f"{kind}_index")[keep], idx) and torch.equal(ref, tokens), kind
    assert (train.action_index >= n).all() and infer.action_index.numel() == 0  # no past-action token at all
    # The plan sits at the same RoPE id: the dropped blocks advanced the counter in both.
    (plan,) = [s for s in train.blocks if s.name == "noisy_action"]
    assert plan.position == int(infer.next_position[0])
    # With the past actions kept, training differs from that context (the comparison can fail).
    with_past = pack([build_training_sample(config, tok, instruction=INSTRUCTIONS[2], condition_dropout=False,
                                            **inputs)], config)
    assert with_past.action_index.min() < n


# ------------------------------------------------------------------------------------------------ guidance

def _reference(pipe, scene, text, noise, steps, scales, past=None):
    """Recompute every token of every context + noisy plan at every step; nesting text, past action, image."""
    cfg, model, (s_text, s_act, s_img) = pipe.model.config, pipe.model, scales
    lat, pix = pipe.encode_history([scene])
    kinds = [dict(), dict(drop_text=True), dict(drop_vision=True)] + ([dict(drop_past_actions=True)] if past is not None else [])
    t = torch.linspace(1, 0, steps, dtype=torch.float64)
    ts = (3.0 * t / (1 + 2.0 * t)).tolist()  # the shifted grid, shift 3 (the scheduler's, test_pipeline.py)
    x, n = noise.clone(), noise.shape[1]
    for i in range(steps - 1):
        seqs = []
        for drop in kinds:
            kw = dict(history_latents=lat[0], history_pixels=pix[0], instruction=text, past_actions=past)
            if past is None:
                kw["drop_past_actions"] = True
            ctx = build_context(cfg, pipe.tokenizer, **{**kw, **drop})
            seqs += [ctx + [noisy_action_block(cfg, x[0, j], ts[i])] for j in range(n)]
        packed = pack(seqs, cfg)
        act, _ = model.predictions(model.forward_packed(packed), packed)
        v = packed.noisy_action_blocks(act).reshape(len(kinds), n, 8, 3)
        g = v[1] + s_text * (v[0] - v[1])
        g = g * (v[0].norm(dim=-1, keepdim=True) / g.norm(dim=-1, keepdim=True)).clamp(0, 1)
        if past is not None:
            g = v[3] + s_act * (g - v[3])
        g = v[2] + s_img * (g - v[2])
        x = x - g[None] * (ts[i] - ts[i + 1])
    return x


@pytest.mark.parametrize("with_past", [True, False])
def test_sampling_with_and_without_past_actions_matches_a_full_recompute_reference(tok, with_past):
    pipe = tiny_pipeline(tok, **DROPPABLE)
    noise, scene = _noise(), frames(4)
    past = normalise(torch.tensor(PAST), pipe.model.config).float() if with_past else None
    out = pipe(scene, INSTRUCTIONS[1], past_actions=PAST if with_past else None, latents=noise, num_inference_steps=4,
               text_guidance_scale=3.0, image_guidance_scale=2.0, action_guidance_scale=2.5, num_trajectories=2,
               output_type="pt")
    ref = _reference(pipe, scene, INSTRUCTIONS[1], noise, 4, (3.0, 2.5, 2.0), past)
    assert (ref - noise).abs().max() > 0.1  # the model moved the sample
    torch.testing.assert_close(out.actions, ref, atol=2e-5, rtol=1e-4)


def test_action_guidance_scale_one_is_plain_conditional_sampling(tok):
    plain = tiny_pipeline(tok, history_actions="interleave")  # no flag: today's conditional sampling
    pipe = tiny_pipeline(tok, **DROPPABLE)
    assert all(torch.equal(a, b) for a, b in zip(plain.model.state_dict().values(), pipe.model.state_dict().values()))
    seen = []
    prepare = pipe.prepare_prefix
    pipe.prepare_prefix = lambda *a, **k: seen.append(set(a[3])) or prepare(*a, **k)  # the contexts prefilled
    kw = dict(past_actions=PAST, latents=_noise(), num_inference_steps=4, num_trajectories=2, output_type="pt")
    ref = plain(frames(5), INSTRUCTIONS[0], **kw).actions
    one = pipe(frames(5), INSTRUCTIONS[0], action_guidance_scale=1.0, **kw).actions
    assert torch.equal(one, ref) and "no_past_action" not in seen[-1]  # bit-identical, no extra context
    default = pipe(frames(5), INSTRUCTIONS[0], **kw).actions
    assert "no_past_action" in seen[-1]
    two = pipe(frames(5), INSTRUCTIONS[0], action_guidance_scale=2.0, **kw).actions
    assert torch.equal(default, two)  # the default is the release's cfg_act_scale = 2
    assert (two - ref).abs().max() > 1e-4  # the stage does something (the comparison can fail)
    # Without past actions there is nothing to guide on: any scale plans from the dropped context alone.
    none = dict(kw, past_actions=None)
    assert torch.equal(pipe(frames(5), INSTRUCTIONS[0], action_guidance_scale=3.0, **none).actions,
                       pipe(frames(5), INSTRUCTIONS[0], **none).actions)
    assert "no_past_action" not in seen[-1]


# ---------------------------------------------------------------------------------------- old configs, checks

def test_models_without_the_flag_refuse_as_before(tok):
    embedded = json.loads(OLD_EMBEDDED.read_text())
    assert "past_actions_droppable" not in embedded  # the earlier embedded vega-sim predates the flag ...
    config = VegaConfig.from_dict(embedded)
    assert config.past_actions_droppable is False
    with pytest.raises(ValueError, match=r"past_actions: required .*past_actions_droppable is False"):
        check_request(config, frames(0, size=(160, 90)), "Turn left.", None, None)  # ... and refuses as before
    plain = tiny_pipeline(tok, history_actions="interleave")
    with pytest.raises(ValueError, match=r"past_actions: required"):
        plain(frames(0), "Turn left.", num_inference_steps=2)
    with pytest.raises(ValueError, match=r"action_guidance_scale: this model was not trained with droppable"):
        plain(frames(0), "Turn left.", past_actions=PAST, action_guidance_scale=2.0, num_inference_steps=2)
    with pytest.raises(ValueError, match=r"action_guidance_scale: expected a finite guidance scale"):
        tiny_pipeline(tok, **DROPPABLE)(frames(0), "x", past_actions=PAST, action_guidance_scale=0.5)


@pytest.mark.parametrize("kw, message", [
    (dict(past_actions_droppable=True), "needs history_actions='interleave'"),
    (dict(DROPPABLE, action_prior="constant_velocity"), "needs action_prior='mean'"),
    (dict(DROPPABLE, action_dropout_prob=0.0), "needs action_dropout_prob > 0"),
    (dict(DROPPABLE, past_actions_droppable=1), "past_actions_droppable must be true or false"),
])
def test_config_refuses_a_flag_it_cannot_honour(kw, message):
    with pytest.raises(ValueError, match=message):
        VegaConfig.tiny(**kw)


# ------------------------------------------------------------------------------------------- trained model

def test_a_model_trained_with_the_flag_plans_with_and_without_past_actions(tmp_path):
    rows = synthetic_rows(4)
    data = tmp_path / "rows"
    rows.save_to_disk(str(data))
    model_config = json.dumps(dict(DROPPABLE, action_dropout_prob=0.5))
    cfg = load_train_config(None, tiny_overrides(str(data), str(tmp_path / "run"), steps=2) + [
        f"model.config={model_config}", "export.enabled=true"])
    result = TrainingRun(cfg).run()
    from vega_hf import VegaPipeline

    saved = json.loads((Path(result.export_dir) / "model" / "config.json").read_text())
    assert saved["past_actions_droppable"] is True  # recorded in config.json
    pipe = VegaPipeline.from_pretrained(result.export_dir)
    pipe.set_progress_bar_config(disable=True)
    scene = list(rows[0]["history_images"])
    kw = dict(num_inference_steps=3, latents=_noise(n=1), output_type="pt")
    alone = pipe(scene, "Turn left at the next intersection.", **kw)  # the mission's call: no other argument
    assert tuple(alone.trajectories.shape) == (1, 1, 8, 3) and torch.isfinite(alone.trajectories).all()
    assert pipe(scene, "Turn left at the next intersection.").trajectories.shape == (1, 1, 8, 3)
    with_past = pipe(scene, "Turn left at the next intersection.", past_actions=PAST, **kw)
    assert torch.isfinite(with_past.trajectories).all()
    assert (with_past.actions - alone.actions).abs().max() > 1e-5  # the past actions reach the plan
    _evaluate_rows_with_and_without_past_actions(pipe, rows)
    # The same folder with the key removed (a config.json written before the flag) refuses the call.
    saved.pop("past_actions_droppable")
    (Path(result.export_dir) / "model" / "config.json").write_text(json.dumps(saved))
    old = VegaPipeline.from_pretrained(result.export_dir)
    with pytest.raises(ValueError, match=r"past_actions: required"):
        old(scene, "Turn left at the next intersection.", **kw)


def _evaluate_rows_with_and_without_past_actions(pipe, rows):
    """`vega-hf evaluate --past-actions both`: the row "vega" plans with each example's past ego deltas, the
    row "vega_no_past_actions" with none; each is the pipeline's own call with the runner's seed."""
    from types import SimpleNamespace

    from vega_hf.commands.evaluate import build_methods
    from vega_hf.eval.baselines import example_past_actions

    examples = [rows[i] for i in range(2)]
    texts = [ex["instruction"] for ex in examples]
    args = SimpleNamespace(baselines="", seed=3, num_trajectories=1, past_actions="both")
    methods = {m.name: m for m in build_methods(args, pipe)}
    assert list(methods) == ["vega", "vega_no_past_actions"]

    def direct(past):
        out = pipe(images=[list(ex["history_images"]) for ex in examples], instruction=texts, num_trajectories=1,
                   past_actions=past, generator=torch.Generator().manual_seed(3))
        return np.asarray(out.trajectories, dtype=np.float64)

    given = np.stack([example_past_actions(ex) for ex in examples])
    with_past, without = (np.asarray(methods[name].plan_fn(examples, texts, 1)[0])  # (plans, selected index)
                          for name in ("vega", "vega_no_past_actions"))
    np.testing.assert_array_equal(with_past, direct(given))
    np.testing.assert_array_equal(without, direct(None))
    assert not np.array_equal(with_past, without)
    with pytest.raises(ValueError, match="past_actions: expected one of"):
        build_methods(SimpleNamespace(**{**vars(args), "past_actions": "some"}), pipe)


def test_plan_command_leaves_past_actions_out_only_for_a_droppable_model():
    """`vega-hf plan` without --past-poses / --past-actions: None for a droppable model, refused otherwise."""
    import argparse
    from types import SimpleNamespace

    from vega_hf.commands.plan import past_actions_from_args

    args = argparse.Namespace(past_poses=None, past_actions=None)
    droppable = SimpleNamespace(history_actions="interleave", past_actions_droppable=True, num_history_frames=4)
    assert past_actions_from_args(args, droppable) is None
    with pytest.raises(ValueError, match="--past-poses"):
        past_actions_from_args(args, SimpleNamespace(**{**vars(droppable), "past_actions_droppable": False}))
