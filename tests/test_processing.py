"""Sequence packing (worked example of processing_vega's docstring), RoPE / dropout rules, input helpers."""

import math

import numpy as np
import pytest
import torch
from helpers import random_inputs, tiny_config, tiny_tokenizer

from vega_hf.utils import poses as P
from vega_hf.models.vega.action_space import (actions_to_plan, from_action_space, normalised_past_actions,
                                              plan_to_actions, to_action_space)
from vega_hf.models.vega.image_processing import fit_size, grid_position_ids, patchify, resize_image, unpatchify
from vega_hf.models.vega.tokenization import check_tokenizer, tokenize_prompt
from vega_hf.models.vega.packing import Block, join, pack
from vega_hf.models.vega.sequence import (build_context, build_training_sample, clean_action_block, noisy_action_block,
                                          noisy_image_block)

# Hand-written expected mask of the worked example (rows = queries, columns = keys).
WORKED_MASK = """
11110000000000000000000
11110000000000000000000
11110000000000000000000
11110000000000000000000
11111111000000000000000
11111111000000000000000
11111111000000000000000
11111111000000000000000
11111111100000000000000
11111111110000000000000
11111111111000000000000
11111111111111100000000
11111111111111100000000
11111111111111100000000
11111111111111100000000
11111111111000011110000
11111111111000011110000
11111111111000011110000
11111111111000011110000
11111111111000011111111
11111111111000011111111
11111111111000011111111
11111111111000011111111
"""
# Issue 16: the action markers are text tokens on und (the release); vega-hf 0.1 put them on act (2), which
# was wrong for release checkpoints and is now only the action_marker_expert="act" convention (below).
WORKED_EXPERTS = [0, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 2, 2, 0, 0, 2, 2, 0, 0, 1, 1, 0]
LEGACY_WORKED_EXPERTS = [0, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 2, 2, 2, 2, 2, 2, 2, 2, 0, 1, 1, 0]
WORKED_ROPE = [0, 0, 0, 0, 1, 1, 1, 1, 2, 3, 4, 5, 5, 5, 5, 5, 5, 5, 5, 6, 6, 6, 6]


def _worked_example(**overrides):
    config = tiny_config(action_horizon=2, **overrides)
    latent = torch.randn(16, 2, 4)  # 1 x 2 latent tokens
    pixels = torch.rand(3, 14, 28) * 2 - 1  # 1 x 2 ViT patches
    blocks = [Block("vae", latent), Block("vit", pixels), Block("text", [config.im_start_token_id, 100,
                                                                          config.im_end_token_id]),
              noisy_action_block(config, torch.randn(2, 3)), clean_action_block(config, torch.randn(2, 3)),
              noisy_image_block(config, torch.randn(16, 2, 4))]
    return config, pack([blocks], config)


def _parse(text):
    return torch.tensor([[c == "1" for c in row] for row in text.split()])


def test_worked_example_matches_hand_written_matrices():
    config, packed = _worked_example()
    assert torch.equal(packed.attention_mask, _parse(WORKED_MASK))
    assert packed.expert_ids.tolist() == WORKED_EXPERTS
    assert packed.position_ids.tolist() == WORKED_ROPE
    assert packed.text_index.tolist() == [0, 3, 4, 7, 8, 9, 10, 11, 14, 15, 18, 19, 22]
    assert packed.text_ids.tolist()[:2] == [config.vision_start_token_id, config.vision_end_token_id]
    assert packed.vit_index.tolist() == [5, 6] and packed.vae_index.tolist() == [1, 2, 20, 21]
    assert packed.action_index.tolist() == [12, 13, 16, 17]
    assert packed.action_noisy.tolist() == [True, True, False, False]
    assert packed.vae_noisy.tolist() == [False, False, True, True]
    assert packed.vit_position_ids.tolist() == [0, 1]  # row * 8 + col in the tiny 8 x 8 ViT table
    assert packed.vae_position_ids.tolist() == [0, 1, 0, 1]
    assert packed.action_position_ids.tolist() == [0, 1, 0, 1]
    assert packed.next_position.tolist() == [6]  # the noisy image does not advance the counter


def test_worked_example_with_the_legacy_marker_routing():
    config, packed = _worked_example(action_marker_expert="act")
    assert packed.expert_ids.tolist() == LEGACY_WORKED_EXPERTS
    assert packed.position_ids.tolist() == WORKED_ROPE and torch.equal(packed.attention_mask, _parse(WORKED_MASK))


def _rope_of(packed, name):
    return next(b.position for b in packed.blocks if b.name == name)


def test_dropout_rope_rules():
    config, tok = tiny_config(), tiny_tokenizer()
    inputs = random_inputs(config, torch.Generator().manual_seed(0))
    kept = pack([build_context(config, tok, history_latents=inputs["history_latents"],
                               history_pixels=inputs["history_pixels"], instruction="Turn left.")], config)
    no_img = pack([build_context(config, tok, history_latents=inputs["history_latents"],
                                 history_pixels=inputs["history_pixels"], instruction="Turn left.",
                                 drop_vision=True)], config)
    no_txt = pack([build_context(config, tok, history_latents=inputs["history_latents"],
                                 history_pixels=inputs["history_pixels"], instruction="Turn left.",
                                 drop_text=True)], config)
    n_text = int((kept.expert_ids == 0).sum()) - 4 * (2 + 2 + 8)  # minus markers and ViT patches of 4 frames
    # Dropped vision keeps its 8 RoPE ids (text starts at 8); dropped text advances nothing.
    assert no_img.position_ids[0] == 8 and no_img.next_position.item() == 8 + n_text
    assert kept.next_position.item() == 8 + n_text
    assert no_txt.next_position.item() == 8 and no_txt.length == kept.length - n_text
    # Training sample with the clean action dropped: the future image still sits at r + 1.
    g = torch.Generator().manual_seed(0)
    config_drop = tiny_config(action_dropout_prob=1.0, text_dropout_prob=0.0, vision_dropout_prob=0.0)
    sample = pack([build_training_sample(config_drop, tok, instruction="Turn left.", generator=g,
                                         **random_inputs(config_drop, g))], config_drop)
    r = _rope_of(sample, "noisy_action")
    assert _rope_of(sample, "noisy_future_vae") == r + 1
    assert not any(b.name == "clean_action" for b in sample.blocks)


def test_samples_never_see_each_other_and_noisy_blocks_are_hidden():
    config, tok = tiny_config(), tiny_tokenizer()
    g = torch.Generator().manual_seed(1)
    samples = [build_training_sample(config, tok, instruction="Go.", generator=g, condition_dropout=False,
                                     **random_inputs(config, g)) for _ in range(2)]
    packed = pack(samples, config)
    same = packed.sample_ids[:, None] == packed.sample_ids[None, :]
    assert not (packed.attention_mask & ~same).any()
    for b in packed.blocks:
        if b.noisy:  # only the block itself sees a noisy block's columns
            rows = torch.ones(packed.length, dtype=torch.bool)
            rows[b.start:b.stop] = False
            assert not packed.attention_mask[rows][:, b.start:b.stop].any()


def test_continuation_of_prefix_equals_one_sequence():
    config, tok = tiny_config(), tiny_tokenizer()
    inputs = random_inputs(config, torch.Generator().manual_seed(2))
    ctx = [build_context(config, tok, history_latents=inputs["history_latents"],
                         history_pixels=inputs["history_pixels"], instruction=i, drop_text=d)
           for i, d in (("Turn left.", False), ("Turn left.", True))]
    prefix = pack(ctx, config)
    cont = [[noisy_action_block(config, torch.randn(8, 3), 0.7)], [noisy_action_block(config, torch.randn(8, 3))],
            [clean_action_block(config, inputs["target_actions"]), noisy_image_block(config, torch.randn(16, 4, 8))]]
    chunk = pack(cont, config, prefix=prefix.prefix_state(), contexts=[0, 1, 0])
    assert chunk.attention_mask.shape == (chunk.length, prefix.length + chunk.length)
    full = join(prefix, chunk)
    direct = pack(ctx + [ctx[0] + cont[0], ctx[1] + cont[1], ctx[0] + cont[2]], config)
    # Rows of the chunk in `full` see the same tokens as the same blocks packed after a copy of the context.
    p = prefix.length
    for s, c in enumerate((0, 1, 0)):
        rows = torch.nonzero(chunk.sample_ids == s).squeeze(1)
        seq_tokens = torch.nonzero(direct.sample_ids == 2 + s).squeeze(1)
        ctx_len = int((prefix.sample_ids == c).sum())
        own = seq_tokens[ctx_len:]
        expected = direct.attention_mask[own][:, seq_tokens]
        got_prefix = full.attention_mask[p + rows][:, torch.nonzero(prefix.sample_ids == c).squeeze(1)]
        got_own = full.attention_mask[p + rows][:, p + rows]
        assert torch.equal(torch.cat([got_prefix, got_own], 1), expected)
        assert torch.equal(full.position_ids[p + rows], direct.position_ids[own])
        assert not full.attention_mask[p + rows][:, torch.nonzero(prefix.sample_ids != c).squeeze(1)].any()
    r0, r1 = prefix.next_position.tolist()
    assert chunk.next_position.tolist() == [r0, r1, r0 + 1]  # noisy blocks never advance; the clean copy does


def test_bad_blocks_raise():
    config = tiny_config()
    with pytest.raises(ValueError, match="kind"):
        Block("audio", None)
    with pytest.raises(ValueError, match="noisy"):
        Block("text", [1], noisy=True)
    with pytest.raises(ValueError, match="VAE latent must be"):
        pack([[Block("vae", torch.randn(4, 2, 2))]], config)
    with pytest.raises(ValueError, match="actions must have shape"):
        noisy_action_block(config, torch.randn(3, 3))
    with pytest.raises(ValueError, match="exceeds"):
        pack([[Block("vit", torch.randn(3, 14, 14 * 9))]], config)


def test_training_sample_validates_world_model_and_history():
    config, tok = tiny_config(), tiny_tokenizer()
    g = torch.Generator().manual_seed(0)
    inputs = random_inputs(config, g)
    with pytest.raises(ValueError, match="future_latent is required"):
        build_training_sample(config, tok, instruction="x", **{**inputs, "future_latent": None})
    with pytest.raises(ValueError, match="future_index must be 7"):
        build_training_sample(config, tok, instruction="x", future_index=3, **inputs)
    with pytest.raises(ValueError, match="past_actions was given"):
        build_training_sample(config, tok, instruction="x", **{**inputs, "past_actions": torch.zeros(3, 3)})
    inter = tiny_config(history_actions="interleave", interleave_length=3)
    with pytest.raises(ValueError, match="frames_per_sequence=3"):
        build_training_sample(inter, tok, instruction="x", **random_inputs(inter, g, frames=4))
    with pytest.raises(ValueError, match="past_actions must be"):
        build_training_sample(inter, tok, instruction="x", **{**random_inputs(inter, g), "past_actions": None})
    blocks = build_training_sample(inter, tok, instruction="x", condition_dropout=False, **random_inputs(inter, g))
    assert [b.name for b in blocks][:5] == ["history_vae_0", "history_vit_0", "past_action_0", "history_vae_1",
                                            "history_vit_1"]


def test_condition_dropout_is_reproducible_and_independent():
    config, tok = tiny_config(), tiny_tokenizer()
    inputs = random_inputs(config, torch.Generator().manual_seed(0))

    def dropped(seed):
        g = torch.Generator().manual_seed(seed)
        return [tuple(b.dropped for b in build_training_sample(config, tok, instruction="x", generator=g, **inputs))
                for _ in range(40)]

    a, b = dropped(3), dropped(3)
    assert a == b and len(set(a)) > 2  # same generator -> same decisions; several patterns occur
    rates = torch.tensor([[d[0], d[8], d[-2]] for d in a], dtype=torch.float).mean(0)  # vision, text, action
    assert 0.05 < rates[0] < 0.6 and 0.05 < rates[1] < 0.6 and rates[2] < 0.35


def test_prompt_tokenization_and_tokenizer_check():
    config, tok = tiny_config(), tiny_tokenizer()
    ids, truncated = tokenize_prompt(config, tok, "Turn left at the next intersection.")
    assert ids[0] == config.im_start_token_id and ids[-1] == config.im_end_token_id and not truncated
    assert "Turn left at the next intersection." in tok.decode(ids[1:-1])
    default_ids, _ = tokenize_prompt(config, tok, "  ")
    assert config.default_instruction in tok.decode(default_ids[1:-1])
    long_ids, truncated = tokenize_prompt(tiny_config(max_instruction_tokens=5), tok, "turn left " * 50)
    assert truncated and len(long_ids) < len(tokenize_prompt(config, tok, "turn left " * 50)[0])
    rf = tiny_config(world_model="random_frame")
    assert "future step 3" in tok.decode(tokenize_prompt(rf, tok, "Go.", future_index=2)[0])
    check_tokenizer(config, tok)
    with pytest.raises(ValueError, match="disagree"):
        check_tokenizer(tiny_config(im_start_token_id=9), tok)


def test_image_sizes_and_patches():
    assert fit_size(1920, 1080, 256, 16) == (256, 144)
    assert fit_size(1920, 1080, 224, 14) == (224, 126)
    assert fit_size(1920, 1080, 64, 16) == (64, 32) and fit_size(1920, 1080, 56, 14) == (56, 28)
    img = (torch.rand(3, 108, 192) * 255).to(torch.uint8)
    x = resize_image(img, 64, 16)
    assert x.shape == (3, 32, 64) and x.min() >= -1 and x.max() <= 1
    import numpy as np
    assert torch.allclose(resize_image(img.permute(1, 2, 0).numpy().astype(np.uint8), 64, 16), x)
    with pytest.raises(ValueError, match="RGB"):
        from PIL import Image
        resize_image(Image.new("L", (8, 8)), 64, 16)
    lat = torch.randn(16, 4, 6)
    tokens, grid = patchify(lat, 2)
    assert grid == (2, 3) and tokens.shape == (6, 64)
    assert torch.equal(tokens[1], lat[:, 0:2, 2:4].permute(1, 2, 0).reshape(-1))  # (row, col, channel) order
    assert torch.equal(unpatchify(tokens, grid, 2, 16), lat)
    assert grid_position_ids((2, 3), 70).tolist() == [0, 1, 2, 70, 71, 72]


def test_action_helpers_against_hand_computed_values():
    config = tiny_config()
    # Straight at 5 m per step with a 0.1 rad left turn on step 2 (in the frame of pose 1).
    deltas = torch.tensor([[5.0, 0.0, 0.0], [5.0, 0.0, 0.1]] + [[0.0, 0.0, 0.0]] * 6, dtype=torch.float64)
    poses = P.deltas_to_poses(deltas)
    assert torch.allclose(poses[1], torch.tensor([10.0, 0.0, 0.1], dtype=torch.float64))
    actions = plan_to_actions(poses, config)
    expected = (deltas - torch.tensor(config.action_mean, dtype=torch.float64)) / torch.tensor(config.action_std,
                                                                                                dtype=torch.float64)
    assert torch.allclose(actions, expected, atol=1e-9)
    assert torch.allclose(actions_to_plan(actions, config), poses, atol=1e-9)
    hist = torch.tensor([[-10.0, 0.0, 0.0], [-5.0, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    past = normalised_past_actions(hist, config)
    assert torch.allclose(past[:, 0], torch.full((2,), (5.0 - 2.2210) / 1.4761, dtype=torch.float64))
    assert math.isclose(float(past[0, 2]), (0 - 0.0106) / 0.0563, rel_tol=1e-9)


def test_constant_velocity_prior_offsets_the_plan_from_the_last_past_delta():
    config = tiny_config(history_actions="interleave", action_prior="constant_velocity")
    std = torch.tensor(config.action_std, dtype=torch.float64)
    past = torch.tensor([[3.0, 0.0, 0.0], [2.0, 0.1, 0.02], [1.0, 0.05, 0.01]], dtype=torch.float64)
    # Continuing the last 0.5 s of motion (1 m, 0.05 m left, 0.01 rad per step) is the all-zero action.
    cv = P.deltas_to_poses(past[-1:].repeat(8, 1))
    assert torch.allclose(plan_to_actions(cv, config, past), torch.zeros(8, 3, dtype=torch.float64), atol=1e-12)
    # A stopped car given zero actions stays exactly where it is.
    stopped = torch.zeros(3, 3, dtype=torch.float64)
    assert torch.equal(actions_to_plan(torch.zeros(8, 3, dtype=torch.float64), config, stopped),
                       torch.zeros(8, 3, dtype=torch.float64))
    deltas = torch.tensor([[1.5, 0.0, 0.0]] * 4 + [[0.0, 0.0, 0.0]] * 4, dtype=torch.float64)
    actions = plan_to_actions(P.deltas_to_poses(deltas), config, past)
    assert torch.allclose(actions, (deltas - past[-1]) / std, atol=1e-12)
    # Batched (B, N, T, A) plans with (B, 1, K-1, A) past deltas, numpy and torch alike.
    batch = actions.expand(2, 3, 8, 3)
    plans = actions_to_plan(batch, config, torch.stack([past, stopped])[:, None])
    assert torch.allclose(plans[0, 1], P.deltas_to_poses(deltas), atol=1e-9)
    assert torch.allclose(plans[1, 2], P.deltas_to_poses(deltas - past[-1]), atol=1e-9)
    np_actions = plan_to_actions(P.deltas_to_poses(deltas).numpy(), config, past.numpy())
    assert np.allclose(np_actions, actions.numpy(), atol=1e-12)
    with pytest.raises(ValueError, match="past_deltas"):
        plan_to_actions(cv, config)
    with pytest.raises(ValueError, match="action_prior"):
        tiny_config(action_prior="constant_velocity")  # without interleaved past actions
    with pytest.raises(ValueError, match="action_prior"):
        tiny_config(history_actions="interleave", action_prior="last")


def test_companded_dx_against_hand_computed_values():
    config = tiny_config(history_actions="interleave", action_prior="constant_velocity", action_dx_knee=2.0,
                         action_mean=[2.5, 0.0, 0.0], action_std=[0.8, 0.1, 0.05])
    dx = torch.tensor([-3.0, -0.5, 0.0, 0.25, 2.0, 5.0], dtype=torch.float64)
    deltas = torch.stack([dx, torch.full_like(dx, 0.1), torch.full_like(dx, 0.01)], -1)
    # sqrt(|dx| * 2) below the 2 m knee, (|dx| + 2) / 2 above, sign kept; dy and dtheta untouched.
    want = torch.tensor([-2.5, -1.0, 0.0, math.sqrt(0.5), 2.0, 3.5], dtype=torch.float64)
    space = to_action_space(deltas, config)
    assert torch.allclose(space[:, 0], want, atol=1e-12) and torch.equal(space[:, 1:], deltas[:, 1:])
    assert torch.allclose(from_action_space(space, config), deltas, atol=1e-12)
    assert np.allclose(to_action_space(deltas.numpy(), config), space.numpy(), atol=1e-12)
    # Past actions are normalised in that space; plan targets are offsets from the companded last past step.
    past = deltas[3:6]  # last past step: dx 5 m
    hist = torch.cat([torch.zeros(1, 3, dtype=torch.float64), P.deltas_to_poses(past)])
    assert torch.allclose(normalised_past_actions(hist, config)[:, 0], (want[3:6] - 2.5) / 0.8, atol=1e-9)
    plan = P.deltas_to_poses(deltas[:1].expand(8, 3) * torch.tensor([0.0, 1.0, 1.0], dtype=torch.float64))
    actions = plan_to_actions(plan, config, past)  # stopping dead from 5 m per step
    assert torch.allclose(actions[:, 0], torch.full((8,), (0.0 - 3.5) / 0.8, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(actions_to_plan(actions, config, past), plan, atol=1e-9)
    with pytest.raises(ValueError, match="action_dx_knee"):
        tiny_config(action_dx_knee=0.0)


def test_frames_to_training_step_end_to_end():
    """PIL frames -> resize -> tiny FLUX-style VAE latents + ViT pixels -> packed sample -> one train step."""
    from helpers import tiny_model, tiny_vae
    from PIL import Image

    from vega_hf.models.vega.image_processing import preprocess_frames, vae_decode, vae_encode

    config, tok, vae = tiny_config(), tiny_tokenizer(), tiny_vae()
    g = torch.Generator().manual_seed(0)
    frames = [Image.fromarray((torch.rand(90, 160, 3, generator=g) * 255).to(torch.uint8).numpy()) for _ in range(5)]
    vae_pixels, vit_pixels = preprocess_frames(frames, config)
    assert vae_pixels.shape == (5, 3, 32, 64) and vit_pixels.shape == (5, 3, 28, 56)
    with torch.no_grad():
        latents = vae_encode(vae, vae_pixels)
        z = vae.encode(vae_pixels).latent_dist.mode()
        assert torch.allclose(latents, (z - 0.1159) * 0.3611)
        assert vae_decode(vae, latents).shape == (5, 3, 32, 64)
    assert latents.shape == (5, 16, 4, 8)
    sample = build_training_sample(config, tok, history_latents=latents[:4], history_pixels=vit_pixels[:4],
                                   instruction="Turn left.", target_actions=torch.randn(8, 3),
                                   future_latent=latents[4], generator=g)
    model = tiny_model().train()
    loss = model(pack([sample], config), generator=g).loss
    loss.backward()
    assert torch.isfinite(loss)
