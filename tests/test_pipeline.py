"""VegaPipeline sampling: cached vs from-scratch reference, CFG, determinism, batching, decoding, best-of-N,
and that every frame / prefix is computed once."""

import math

import numpy as np
import pytest
import torch
from helpers import INSTRUCTIONS, frames, tiny_pipeline, tiny_tokenizer

from vega_hf.utils import poses as P
from vega_hf.pipelines.vega.guidance import guide_actions, guide_image
from vega_hf.models.vega.action_space import normalise
from vega_hf.models.vega.image_processing import patchify, unpatchify
from vega_hf.models.vega.packing import pack
from vega_hf.models.vega.sequence import build_context, clean_action_block, noisy_action_block, noisy_image_block


@pytest.fixture(scope="module")
def tok():
    return tiny_tokenizer()


def grid(n, shift):
    t = torch.linspace(1, 0, n, dtype=torch.float64)
    return (shift * t / (1 + (shift - 1) * t)).tolist()


def renorm(v, ref, dims):
    ratio = (ref.norm(dim=dims, keepdim=True) / v.norm(dim=dims, keepdim=True)).clamp(0, 1)
    return v * ratio


def reference_actions(pipe, scenes, texts, noise, steps, shift, s_text, s_img, past=None):
    """Recompute every token of every full sequence (context + noisy action) at every step, from scratch."""
    cfg, model = pipe.model.config, pipe.model
    lat, pix = pipe.encode_history(scenes)
    b, n = noise.shape[:2]
    kinds = [dict(), dict(drop_text=True), dict(drop_vision=True)]
    ts, x = grid(steps, shift), noise.clone()
    for i in range(steps - 1):
        seqs = []
        for s in range(b):
            kw = dict(history_latents=lat[s], history_pixels=pix[s], instruction=texts[s],
                      past_actions=None if past is None else past[s])
            for drop in kinds:
                ctx = build_context(cfg, pipe.tokenizer, **kw, **drop)
                seqs += [ctx + [noisy_action_block(cfg, x[s, j], ts[i])] for j in range(n)]
        packed = pack(seqs, cfg)
        act, _ = model.predictions(model.forward_packed(packed), packed)
        v = packed.noisy_action_blocks(act).reshape(b, 3, n, *x.shape[2:])
        v_txt = renorm(v[:, 1] + s_text * (v[:, 0] - v[:, 1]), v[:, 0], -1) if s_text > 1 else v[:, 0]
        g = v[:, 2] + s_img * (v_txt - v[:, 2]) if s_img > 1 else v_txt
        x = x - g * (ts[i] - ts[i + 1])
    return x


@pytest.mark.parametrize("interleave", [False, True])
def test_cached_sampling_equals_full_recompute_reference(tok, interleave):
    kw = dict(history_actions="interleave") if interleave else {}
    pipe = tiny_pipeline(tok, **kw)
    scenes, texts = [frames(1), frames(2)], [INSTRUCTIONS[1], INSTRUCTIONS[3]]
    noise = torch.randn(2, 2, 8, 3, generator=torch.Generator().manual_seed(0))
    past_raw = np.array([[[1.0, 0.01, 0.0], [1.2, 0.0, 0.02], [1.1, -0.02, 0.01]]] * 2) if interleave else None
    args = dict(num_inference_steps=4, timestep_shift=3.0, text_guidance_scale=4.0, image_guidance_scale=2.0)
    out = pipe(scenes, texts, latents=noise, num_trajectories=2, past_actions=past_raw, output_type="pt", **args)
    nocache = pipe(scenes, texts, latents=noise, num_trajectories=2, past_actions=past_raw, output_type="pt",
                   use_kv_cache=False, **args)
    past = None if past_raw is None else normalise(torch.tensor(past_raw), pipe.model.config).float()
    ref = reference_actions(pipe, scenes, texts, noise, 4, 3.0, 4.0, 2.0, past)
    assert (ref - noise).abs().max() > 0.1  # the model moved the sample
    torch.testing.assert_close(out.actions, ref, atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(nocache.actions, ref, atol=2e-5, rtol=1e-4)


def test_constant_velocity_prior_plans_are_the_actions_added_to_the_last_past_delta(tok):
    pipe = tiny_pipeline(tok, history_actions="interleave", action_prior="constant_velocity")
    std = torch.tensor(pipe.model.config.action_std, dtype=torch.float64)
    past = np.array([[[1.0, 0.01, 0.0], [1.2, 0.0, 0.02], [1.1, -0.02, 0.01]], np.zeros((3, 3))])
    noise = torch.randn(2, 2, 8, 3, generator=torch.Generator().manual_seed(0))
    out = pipe([frames(1), frames(2)], [INSTRUCTIONS[1], INSTRUCTIONS[3]], latents=noise, num_trajectories=2,
               past_actions=past, num_inference_steps=3, output_type="pt")
    for b in range(2):
        for n in range(2):
            deltas = out.actions[b, n].double() * std + torch.as_tensor(past[b, -1])
            torch.testing.assert_close(out.trajectories[b, n].double(), P.deltas_to_poses(deltas), atol=1e-5,
                                       rtol=1e-5)


def test_denoising_steps_reuse_one_sequence_layout(tok, monkeypatch):
    """Routing, RoPE and the grouped mask are built once per sampling loop, not once per step (the values
    change, the layout does not); the cached-vs-reference tests above show the reused layout is right."""
    pipe = tiny_pipeline(tok)
    calls = []
    original = pipe.model.sequence_layout
    monkeypatch.setattr(pipe.model, "sequence_layout", lambda *a, **k: calls.append(1) or original(*a, **k))
    counts = []
    for steps in (3, 7):
        calls.clear()
        pipe(frames(1), INSTRUCTIONS[0], num_inference_steps=steps, generator=torch.Generator().manual_seed(0))
        counts.append(len(calls))
    assert counts == [2, 2]  # the prefill, then the action chunk of every step


def reference_future(pipe, scene, text, plan, noise, steps, shift, scales):
    """From-scratch future image as the release's inference_image: contexts cond / no-text / no-image with the
    clean plan, and no-action = the prefix before the plan (noisy image at RoPE id r: issue 16 fixed the 0.1
    code, which packed a dropped plan block and put the image at r + 1); every token recomputed each step;
    nesting of cfg_renorm_type="text_channel" (text renormed per token vs v_cond, then action, then image;
    0.1 nested text, image, action with a global renorm)."""
    cfg, model = pipe.model.config, pipe.model
    lat, pix = pipe.encode_history([scene])
    kw = dict(history_latents=lat[0], history_pixels=pix[0], instruction=text)
    ctxs = [build_context(cfg, pipe.tokenizer, **kw) + [clean_action_block(cfg, plan)],
            build_context(cfg, pipe.tokenizer, **kw, drop_text=True) + [clean_action_block(cfg, plan)],
            build_context(cfg, pipe.tokenizer, **kw, drop_vision=True) + [clean_action_block(cfg, plan)],
            build_context(cfg, pipe.tokenizer, **kw)]
    ts, x = grid(steps, shift), noise.clone()
    for i in range(steps - 1):
        packed = pack([c + [noisy_image_block(cfg, x, ts[i])] for c in ctxs], cfg)
        r = int(pack([ctxs[3]], cfg).next_position[0])  # the cond prefix's next RoPE id
        ids = [b.position for b in packed.blocks if b.noisy]
        assert ids[0] == ids[2] == r + 1 and ids[3] == r  # cond / no-image after the plan; no-action at r
        _, img = model.predictions(model.forward_packed(packed), packed)
        v = img.reshape(4, -1, img.shape[-1])
        s_t, s_a, s_i = scales[0], scales[2], scales[1]
        v_text = v[1] + s_t * (v[0] - v[1])
        v_text = v_text * (v[0].norm(dim=-1, keepdim=True) / (v_text.norm(dim=-1, keepdim=True) + 1e-8)).clamp(0, 1)
        v_act = v[3] + s_a * (v_text - v[3])
        g = v[2] + s_i * (v_act - v[2])
        tokens, hw = patchify(x, cfg.latent_patch_size)
        x = unpatchify(tokens - g * (ts[i] - ts[i + 1]), hw, cfg.latent_patch_size, cfg.latent_channels)
    return x


def test_future_image_equals_full_recompute_reference(tok):
    pipe = tiny_pipeline(tok)
    scene, text = frames(3), INSTRUCTIONS[2]
    fnoise = torch.randn(1, 16, 4, 8, generator=torch.Generator().manual_seed(5))
    args = dict(num_inference_steps=3, generate_future_image=True, future_image_latents=fnoise,
                future_num_inference_steps=4, future_text_guidance_scale=3.0, future_image_guidance_scale=1.5,
                future_action_guidance_scale=2.0, output_type="latent", generator=torch.Generator().manual_seed(1))
    out = pipe([scene], [text], **args)
    assert out.future_images.shape == (1, 16, 4, 8)
    ref = reference_future(pipe, scene, text, out.actions[0, 0], fnoise[0], 4, 3.0, (3.0, 1.5, 2.0))
    assert (ref - fnoise[0]).abs().max() > 0.1
    torch.testing.assert_close(out.future_images[0], ref, atol=5e-5, rtol=1e-4)
    args["generator"] = torch.Generator().manual_seed(1)
    nocache = pipe([scene], [text], use_kv_cache=False, **args)
    torch.testing.assert_close(nocache.future_images, out.future_images, atol=5e-5, rtol=1e-4)


def test_guidance_one_equals_conditional_only(tok):
    pipe = tiny_pipeline(tok)
    scenes, texts = [frames(4)], [INSTRUCTIONS[4]]
    noise = torch.randn(1, 2, 8, 3, generator=torch.Generator().manual_seed(2))
    out = pipe(scenes, texts, latents=noise, num_trajectories=2, num_inference_steps=4, text_guidance_scale=1.0,
               image_guidance_scale=1.0, output_type="pt")
    cond_only = reference_actions(pipe, scenes, texts, noise, 4, 3.0, 1.0, 1.0)
    torch.testing.assert_close(out.actions, cond_only, atol=2e-5, rtol=1e-4)
    guided = pipe(scenes, texts, latents=noise, num_trajectories=2, num_inference_steps=4, output_type="pt")
    assert (guided.actions - out.actions).abs().max() > 1e-3  # guidance > 1 does change the plan
    # The combination formulas themselves reduce to the conditional velocity at scale 1.
    v = torch.randn(4, 2, 8, 3, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(guide_actions(v[0], v[1], v[2], 1.0, 1.0), v[0])
    img = torch.randn(4, 2, 6, 64, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(guide_image(img[0], img[1], img[2], img[3], 1.0, 1.0, 1.0), img[0])
    assert not torch.allclose(guide_actions(v[0], v[1], v[2], 4.0, 2.0), v[0])


def test_same_generator_is_deterministic_and_batch_equals_alone(tok):
    pipe = tiny_pipeline(tok)
    a, b = frames(5), frames(6)
    args = dict(num_inference_steps=3, num_trajectories=2, generate_future_image=True, future_num_inference_steps=3,
                output_type="pt")
    run = lambda scenes, texts, seeds: pipe(scenes, texts, generator=[torch.Generator().manual_seed(s) for s in seeds],
                                            **args)  # noqa: E731
    alone_a, again_a = run([a], [INSTRUCTIONS[1]], [7]), run([a], [INSTRUCTIONS[1]], [7])
    assert torch.equal(alone_a.actions, again_a.actions) and torch.equal(alone_a.future_images, again_a.future_images)
    alone_b = run([b], [INSTRUCTIONS[5]], [8])
    both = run([a, b], [INSTRUCTIONS[1], INSTRUCTIONS[5]], [7, 8])
    torch.testing.assert_close(both.actions, torch.cat([alone_a.actions, alone_b.actions]), atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(both.future_images, torch.cat([alone_a.future_images, alone_b.future_images]),
                               atol=1e-4, rtol=1e-3)
    other = run([a], [INSTRUCTIONS[1]], [9])
    assert (other.actions - alone_a.actions).abs().max() > 1e-3


def test_output_types_and_shapes(tok):
    pipe = tiny_pipeline(tok)
    scenes = [frames(1), frames(2)]
    common = dict(num_inference_steps=2, num_trajectories=3, generate_future_image=True, future_num_inference_steps=2)
    out = pipe(scenes, INSTRUCTIONS[1], output_type="np", generator=torch.Generator().manual_seed(0), **common)
    assert out.trajectories.shape == (2, 3, 8, 3) and out.trajectories.dtype == np.float64
    assert out.actions.shape == (2, 3, 8, 3) and out.selected_index.tolist() == [0, 0]
    assert out.future_images.shape == (2, 32, 64, 3) and 0 <= out.future_images.min() <= out.future_images.max() <= 1
    pt = pipe(scenes, INSTRUCTIONS[1], output_type="pt", generator=torch.Generator().manual_seed(0), **common)
    assert isinstance(pt.trajectories, torch.Tensor) and pt.future_images.shape == (2, 3, 32, 64)
    np.testing.assert_allclose(pt.future_images.permute(0, 2, 3, 1).numpy(), out.future_images, atol=1e-6)
    pil = pipe(scenes, INSTRUCTIONS[1], output_type="pil", generator=torch.Generator().manual_seed(0), **common)
    assert len(pil.future_images) == 2 and pil.future_images[0].size == (64, 32) and pil.future_images[0].mode == "RGB"
    traj, actions, selected, future = pipe(scenes, INSTRUCTIONS[1], generator=torch.Generator().manual_seed(0),
                                           return_dict=False, **common)
    np.testing.assert_array_equal(traj, out.trajectories)
    np.testing.assert_array_equal(future, out.future_images)
    plain = pipe(frames(1), "Keep the current lane and speed.", num_inference_steps=2)
    assert plain.trajectories.shape == (1, 1, 8, 3) and plain.future_images is None


def _constant_action_pipe(tok, raw_delta):
    """A pipeline whose action head outputs the constant velocity -normalise(raw_delta): from zero noise the
    Euler sum gives x0 = normalise(raw_delta) for every step, whatever the guidance."""
    pipe = tiny_pipeline(tok)
    cfg = pipe.model.config
    with torch.no_grad():
        pipe.model.embed2act.weight.zero_()
        pipe.model.embed2act.bias.copy_(-normalise(torch.tensor(raw_delta, dtype=torch.float32), cfg))
    return pipe


def test_zero_plan_decodes_to_origin(tok):
    pipe = _constant_action_pipe(tok, [0.0, 0.0, 0.0])
    out = pipe(frames(1), INSTRUCTIONS[0], latents=torch.zeros(1, 1, 8, 3), num_inference_steps=5)
    cfg = pipe.model.config
    expected = -np.asarray(cfg.action_mean) / np.asarray(cfg.action_std)
    np.testing.assert_allclose(out.actions[0, 0], np.tile(expected, (8, 1)), atol=1e-5)
    np.testing.assert_allclose(out.trajectories, 0.0, atol=1e-5)


def test_known_deltas_integrate_to_hand_computed_poses(tok):
    # 1 m forward then a quarter turn left at every step: a unit square, back at the origin every 4 steps.
    pipe = _constant_action_pipe(tok, [1.0, 0.0, math.pi / 2])
    out = pipe(frames(1), INSTRUCTIONS[0], latents=torch.zeros(1, 1, 8, 3), num_inference_steps=3)
    square = [(1, 0, math.pi / 2), (1, 1, math.pi), (0, 1, -math.pi / 2), (0, 0, 0)] * 2
    got = out.trajectories[0, 0]
    np.testing.assert_allclose(got[:, :2], np.array(square)[:, :2], atol=1e-4)
    heading_err = (got[:, 2] - np.array(square)[:, 2] + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(heading_err, 0.0, atol=1e-4)


def test_best_of_n_records_choice_and_future_image_follows_it(tok):
    pipe = tiny_pipeline(tok)
    scene, text = frames(2), INSTRUCTIONS[6]
    noise = torch.randn(1, 3, 8, 3, generator=torch.Generator().manual_seed(3))
    fnoise = torch.randn(1, 16, 4, 8, generator=torch.Generator().manual_seed(4))
    seen = []

    def select(s, plans):
        seen.append((s, plans.shape))
        return np.int64(2)

    common = dict(num_inference_steps=3, generate_future_image=True, future_image_latents=fnoise,
                  future_num_inference_steps=3, output_type="latent")
    best = pipe(scene, text, latents=noise, num_trajectories=3, select=select, **common)
    assert best.selected_index.tolist() == [2]
    assert seen[0][1] == (3, 8, 3) and seen[0][0]["instruction"] == text and seen[0][0]["index"] == 0
    single = [pipe(scene, text, latents=noise[:, k:k + 1], **common) for k in (2, 0)]
    torch.testing.assert_close(best.actions[:, 2:3], single[0].actions, atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(best.future_images, single[0].future_images, atol=5e-5, rtol=1e-4)
    assert (best.future_images - single[1].future_images).abs().max() > 1e-3
    custom = pipe(scene, text, latents=noise, num_trajectories=3, num_inference_steps=2,
                  scenes=[{"token": "abc"}], select=lambda s, plans: 1 if s["token"] == "abc" else 0)
    assert custom.selected_index.tolist() == [1]


def test_each_frame_and_prefix_computed_once(tok, monkeypatch):
    pipe = tiny_pipeline(tok)
    calls = {"vae": [], "vit": [], "cache": 0, "chunk": []}
    encode, vit_forward = pipe.vae.encode, pipe.model.vit_model.encoder.forward
    build, chunk = pipe.model.build_cache, pipe.model.forward_chunk
    monkeypatch.setattr(pipe.vae, "encode", lambda x, *a, **k: calls["vae"].append(len(x)) or encode(x, *a, **k))
    monkeypatch.setattr(pipe.model.vit_model.encoder, "forward",
                        lambda inputs_embeds, **k: calls["vit"].append(len(inputs_embeds)) or vit_forward(
                            inputs_embeds=inputs_embeds, **k))

    def count_cache(prefix):
        calls["cache"] += 1
        return build(prefix)

    def count_chunk(c, cache, return_cache=False, **kw):
        calls["chunk"].append(c.length)
        return chunk(c, cache, return_cache=return_cache, **kw)

    monkeypatch.setattr(pipe.model, "build_cache", count_cache)
    monkeypatch.setattr(pipe.model, "forward_chunk", count_chunk)
    pipe([frames(1), frames(2)], INSTRUCTIONS[1], num_inference_steps=5, num_trajectories=6,
         generate_future_image=True, future_num_inference_steps=4, generator=torch.Generator().manual_seed(0))
    assert calls["vae"] == [2] * 4  # 2 scenes x 4 frames, each once, in pairs (encoders.encode_in_pairs)
    assert calls["vit"] == [4, 4]  # per scene prefill: the ViT sees each frame once (no-text shares it)
    assert calls["cache"] == 2  # one prefill per scene, all contexts and trajectories included
    steps = [2 * 3 * 6 * 10] * 4  # one forward per step: scenes x 3 CFG contexts x 6 trajectories x 10 tokens
    clean = [2 * 3 * 10]  # the chosen plan appended to the contexts that condition on it
    image = [2 * 4 * (8 + 2)] * 3  # 4 image contexts x (8 latent tokens + 2 markers)
    assert calls["chunk"] == steps + clean + image


def test_sampled_history_posterior_is_an_option(tok):
    pipe = tiny_pipeline(tok)
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    mean = pipe(frames(1), INSTRUCTIONS[1], num_inference_steps=2, generator=g(), output_type="pt")
    mean2 = pipe(frames(1), INSTRUCTIONS[1], num_inference_steps=2, generator=g(), output_type="pt")
    sampled = pipe(frames(1), INSTRUCTIONS[1], num_inference_steps=2, generator=g(), output_type="pt",
                   sample_history_latents=True)
    assert torch.equal(mean.actions, mean2.actions)
    assert (sampled.actions - mean.actions).abs().max() > 1e-6
