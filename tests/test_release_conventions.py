"""Issue 16: the authors' release conventions (architecture.md §4, §5, §8) and the vega-hf 0.1 ones, the config
fields that choose between them, their validation and legacy loading, and epsilon sampling."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from helpers import INSTRUCTIONS, frames, tiny_config, tiny_pipeline, tiny_tokenizer

from vega_hf import VegaConfig
from vega_hf.models.vega.configuration_vega import LEGACY_CONVENTIONS
from vega_hf.models.vega.image_processing import preprocess_frames, release_size, resize_frame
from vega_hf.models.vega.packing import pack
from vega_hf.models.vega.sequence import build_context, noisy_action_block
from vega_hf.models.vega.tokenization import tokenize_prompt
from vega_hf.pipelines.vega.guidance import guide_image

UND, ACT = 0, 2


@pytest.fixture(scope="module")
def tok():
    return tiny_tokenizer()


# ------------------------------------------------------------------------------------------ config fields
def test_defaults_are_the_release_inference_conventions():
    c = VegaConfig.tiny()
    assert (c.action_marker_expert, c.image_resample, c.vit_input, c.prompt_trailing_space) == \
        ("und", "pil_bicubic", "vae_image", True)
    assert VegaConfig().prompt_template.endswith("steps. ")  # the release's template keeps its trailing space


@pytest.mark.parametrize("field,value", [("action_marker_expert", "gen"), ("image_resample", "bilinear"),
                                         ("vit_input", "full"), ("prompt_trailing_space", "yes"),
                                         ("vega_hf_convention_version", 0)])
def test_bad_convention_values_are_refused_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        VegaConfig.tiny(**{field: value})


def test_config_json_without_the_keys_loads_with_the_0_1_conventions(tmp_path):
    VegaConfig.tiny().save_pretrained(tmp_path)
    path = tmp_path / "config.json"
    data = json.loads(path.read_text())
    assert data["vega_hf_convention_version"] == 2 and data["action_marker_expert"] == "und"
    assert VegaConfig.from_pretrained(tmp_path).image_resample == "pil_bicubic"  # round trip
    for key in (*LEGACY_CONVENTIONS, "vega_hf_convention_version"):
        del data[key]
    path.write_text(json.dumps(data))
    old = VegaConfig.from_pretrained(tmp_path)
    assert {k: getattr(old, k) for k in LEGACY_CONVENTIONS} == LEGACY_CONVENTIONS
    data["vit_input"] = "vae_image"  # an explicit key wins over the legacy fill
    path.write_text(json.dumps(data))
    assert VegaConfig.from_pretrained(tmp_path).vit_input == "vae_image"


# ---------------------------------------------------------------------------------------------- markers
def _marker_experts(config, tok):
    g = torch.Generator().manual_seed(0)
    k = config.num_history_frames
    past = torch.randn(k - 1, 3, generator=g) if config.history_actions == "interleave" else None
    blocks = build_context(config, tok, history_latents=torch.randn(k, 16, 4, 8, generator=g),
                           history_pixels=torch.rand(k, 3, 28, 56, generator=g), instruction="Go.",
                           past_actions=past) + [noisy_action_block(config, torch.randn(8, 3, generator=g))]
    packed = pack([blocks], config)
    ids, experts = packed.text_ids, packed.expert_ids[packed.text_index]
    markers = (ids == config.action_start_token_id) | (ids == config.action_end_token_id)
    return experts[markers].tolist(), packed.expert_ids[packed.action_index].tolist()


@pytest.mark.parametrize("history_actions", ["none", "interleave"])
def test_action_markers_are_und_text_tokens_and_only_action_tokens_go_to_act(tok, history_actions):
    markers, actions = _marker_experts(tiny_config(history_actions=history_actions), tok)
    n_blocks = 1 + (3 if history_actions == "interleave" else 0)  # interleaved past actions: 3 more blocks
    assert markers == [UND] * 2 * n_blocks and set(actions) == {ACT}
    legacy, _ = _marker_experts(tiny_config(history_actions=history_actions, action_marker_expert="act"), tok)
    assert legacy == [ACT] * 2 * n_blocks


def test_marker_routing_changes_the_plan_of_the_same_weights(tok):
    noise = torch.randn(1, 1, 8, 3, generator=torch.Generator().manual_seed(3))
    plans = []
    for expert in ("und", "act"):
        pipe = tiny_pipeline(tok, action_marker_expert=expert)
        plans.append(pipe([frames(1)], INSTRUCTIONS[1], latents=noise, num_inference_steps=3, output_type="pt").actions)
    assert (plans[0] - plans[1]).abs().max() > 1e-4


# ----------------------------------------------------------------------------------------------- images
@pytest.mark.parametrize("size,max_size,stride,want", [
    ((1920, 1080), 256, 16, (256, 144)),   # CAM_F0 -> the release's VAE input
    ((256, 144), 224, 14, (224, 126)),     # the VAE-size image -> the release's ViT input
    ((1920, 1080), 224, 14, (224, 126)),   # training: the full frame -> ViT
    ((100, 50), 256, 16, (256, 128)),      # min short edge 128: scale 2.56 (the release upscales small images)
    ((100, 1000), 256, 16, (32, 256)),     # 128 x 1280, then capped to long edge 256 (26 px -> 32)
    ((2048, 2048), 2048, 16, (880, 880)),  # max-pixels cap: scale 1806336 / 2048^2, 882 px -> 880
])
def test_release_size_rule_by_hand(size, max_size, stride, want):
    assert release_size(*size, max_size, stride) == want


def _pil_reference(array, w, h):
    from PIL import Image

    x = np.asarray(Image.fromarray(array).resize((w, h), Image.BICUBIC))
    return (torch.from_numpy(x.copy()).permute(2, 0, 1).float() / 255 - 0.5) / 0.5


def test_inference_resamples_with_pil_bicubic_and_makes_the_vit_input_from_the_vae_image():
    config = tiny_config()  # VAE max 64 / stride 16, ViT max 56 / stride 14
    frame = np.random.default_rng(0).integers(0, 256, (90, 160, 3), dtype=np.uint8)
    vae, vit = preprocess_frames([frame], config)
    assert torch.equal(vae[0], _pil_reference(frame, 64, 32))
    from PIL import Image

    vae_u8 = np.asarray(Image.fromarray(frame).resize((64, 32), Image.BICUBIC))
    assert torch.equal(vit[0], _pil_reference(vae_u8, 56, 28))
    # vit_input="frame" (the training path): from the full frame, which differs in the pixels.
    _, vit_frame = preprocess_frames([frame], tiny_config(vit_input="frame"))
    assert torch.equal(vit_frame[0], _pil_reference(frame, 56, 28)) and not torch.equal(vit_frame[0], vit[0])
    assert torch.equal(resize_frame(config, frame, "vit"), vit_frame[0])  # training: always the full frame
    # The 0.1 antialiased float resize is another image.
    old_vae, _ = preprocess_frames([frame], tiny_config(image_resample="torch_bicubic_antialias"))
    assert old_vae.shape == vae.shape and (old_vae - vae).abs().max() > 1e-3


# ----------------------------------------------------------------------------------------------- prompt
def test_inference_prompt_keeps_the_trailing_space_and_training_strips_it(tok):
    config = tiny_config()
    infer, _ = tokenize_prompt(config, tok, INSTRUCTIONS[1])
    train, _ = tokenize_prompt(config, tok, INSTRUCTIONS[1], training=True)
    assert len(infer) == len(train) + 1 and infer[-1] == train[-1] == config.im_end_token_id
    assert tok.decode([infer[-2]]) == " " and infer[:-2] == train[:-1]
    legacy, _ = tokenize_prompt(tiny_config(prompt_trailing_space=False), tok, INSTRUCTIONS[1])
    assert legacy == train


# ---------------------------------------------------------------------------------------- future image
def test_guide_image_nests_text_renormed_per_token_then_action_then_image():
    g = torch.Generator().manual_seed(0)
    cond, notext, noimg, noact = (torch.randn(2, 5, 4, generator=g) for _ in range(4))
    got = guide_image(cond, notext, noimg, noact, text_scale=4.0, image_scale=2.0, action_scale=3.0)
    v = notext + 4.0 * (cond - notext)
    v = v * (cond.norm(dim=-1, keepdim=True) / (v.norm(dim=-1, keepdim=True) + 1e-8)).clamp(0, 1)
    v = noact + 3.0 * (v - noact)
    torch.testing.assert_close(got, noimg + 2.0 * (v - noimg), atol=1e-6, rtol=1e-6)


def test_no_action_image_context_is_the_prefix_before_the_plan(tok, monkeypatch):
    """The no-action branch's noisy image sits at the cond prefix's next RoPE id r, the others at r + 1."""
    import vega_hf.pipelines.vega.pipeline_vega as module

    packed = []
    real_pack = module.pack
    monkeypatch.setattr(module, "pack", lambda *a, **k: packed.append(real_pack(*a, **k)) or packed[-1])
    pipe = tiny_pipeline(tok)
    pipe([frames(2)], INSTRUCTIONS[0], num_inference_steps=2, generate_future_image=True,
         future_num_inference_steps=2, future_text_guidance_scale=1.0, future_image_guidance_scale=1.0,
         future_action_guidance_scale=2.0, output_type="latent")
    image_chunk = [p for p in packed if p.vae_noisy.any()][-1]
    ids = [b.position for b in image_chunk.blocks if b.kind == "vae" and b.noisy]
    assert len(ids) == 2 and ids[1] == ids[0] - 1  # [cond after the plan, no-action]
    assert all(b.kind == "vae" for b in image_chunk.blocks)  # no dropped plan block packed any more


# ---------------------------------------------------------------------------------------------- epsilon
def _pipes(tok):
    return tiny_pipeline(tok), tiny_pipeline(tok, loss_type="epsilon")  # the same weights


def test_epsilon_model_actions_are_converted_to_velocities(tok):
    """One model evaluation (2 grid points, t = 1 -> 0, no CFG): a velocity model moves x to x - p; an epsilon
    model's p is eps, so v = (p - x) / (1 - t), with 1 - t clamped to 1e-3 at t = 1 (prediction_to_velocity)."""
    vel, eps = _pipes(tok)
    noise = torch.randn(1, 2, 8, 3, generator=torch.Generator().manual_seed(4))
    kw = dict(latents=noise, num_trajectories=2, num_inference_steps=2, text_guidance_scale=1.0,
              image_guidance_scale=1.0, output_type="pt")
    a_vel = vel([frames(3)], INSTRUCTIONS[2], **kw).actions
    a_eps = eps([frames(3)], INSTRUCTIONS[2], **kw).actions
    assert (a_vel - a_eps).abs().max() > 1e-2  # 0.1 sampled both alike (bit-identical plans)
    p = noise - a_vel  # the head output (same weights, same inputs)
    torch.testing.assert_close(a_eps, noise - (p - noise) / 1e-3, atol=1e-3, rtol=1e-4)


def test_epsilon_model_future_image_is_converted_to_velocities(tok):
    vel, eps = _pipes(tok)
    scene, plan = frames(5), torch.randn(1, 8, 3, generator=torch.Generator().manual_seed(6))
    noise = torch.randn(1, 16, 4, 8, generator=torch.Generator().manual_seed(7))
    out = []
    for pipe in (vel, eps):
        from vega_hf.pipelines.vega.input_checks import check_request

        request = check_request(pipe.model.config, [scene], INSTRUCTIONS[0], None, None)
        lat, pix = pipe.encode_history(request.frames)
        evaluator, table = pipe.prepare_prefix(request, lat, pix, {"cond"}, pipe.model.config.future_frame_index)
        out.append(pipe.sample_future_image(evaluator, table, plan, noise, 2, 3.0, 1.0, 1.0, 1.0))
    assert (out[0] - out[1]).abs().max() > 1e-2
    torch.testing.assert_close(out[1], noise - ((noise - out[0]) - noise) / 1e-3, atol=2e-3, rtol=1e-4)
