"""VegaModel: block isolation, backends, KV cache, overfitting, save/load, 7B geometry, conventions."""

import math

import pytest
import torch
from helpers import INSTRUCTIONS, random_inputs, tiny_config, tiny_model, tiny_tokenizer, training_batch
from transformers import AutoModel, SiglipVisionModel

from vega_hf import VegaConfig, VegaModel
from vega_hf.models.vega.attention import GroupedMask
from vega_hf.models.vega.embeddings import encode_vit_patches, sincos_1d, sincos_2d_table, timestep_embedding
from vega_hf.models.vega.image_processing import grid_position_ids, patchify
from vega_hf.models.vega.packing import join, pack
from vega_hf.models.vega.sequence import build_context, clean_action_block, noisy_action_block, noisy_image_block


@pytest.fixture(scope="module")
def tok():
    return tiny_tokenizer()


def _per_token(model, packed):
    """Final hidden states of every token, zero-padded to the widest expert: (L, D_max)."""
    out = model.forward_packed(packed)
    width = max(h.shape[1] for h in out.hidden_states)
    full = torch.zeros(packed.length, width)
    for h, idx in zip(out.hidden_states, out.routing.index):
        full[idx, : h.shape[1]] = h
    return full


def test_noisy_inputs_change_no_other_block(tok):
    config = tiny_config()
    model = tiny_model()
    packed = training_batch(config, tok, num_samples=2, condition_dropout=False)
    packed = packed.replace(action_timesteps=torch.where(packed.action_noisy, 0.6, 0.0),
                            vae_timesteps=torch.where(packed.vae_noisy, 0.4, 0.0))
    with torch.no_grad():
        base = _per_token(model, packed)
        for kind in ("action", "vae"):
            noisy = getattr(packed, f"{kind}_noisy")
            values = getattr(packed, f"{kind}_tokens").clone()
            values[noisy] += torch.randn_like(values[noisy])
            t = getattr(packed, f"{kind}_timesteps").clone()
            t[noisy] = 0.9
            moved = _per_token(model, packed.replace(**{f"{kind}_tokens": values, f"{kind}_timesteps": t}))
            in_block = torch.zeros(packed.length, dtype=torch.bool)
            for b in packed.blocks:
                if b.noisy and b.kind == kind:
                    in_block[b.start:b.stop] = True
            assert torch.equal(moved[~in_block], base[~in_block]), kind
            assert (moved[in_block] - base[in_block]).abs().max() > 1e-3, kind  # the block itself does change


def _flex_uncompiled(monkeypatch):
    # transformers compiles flex_attention on first use (~30 s on this CPU); run torch's unfused kernel instead.
    import transformers.integrations.flex_attention as tfa
    from torch.nn.attention.flex_attention import flex_attention

    monkeypatch.setattr(tfa, "compile_friendly_flex_attention",
                        lambda q, k, v, training=False, **kw: flex_attention(q, k, v, **kw))


@pytest.mark.filterwarnings("ignore:flex_attention called without torch.compile")
def test_backends_agree(tok, monkeypatch):
    _flex_uncompiled(monkeypatch)
    config = tiny_config()
    packed = training_batch(config, tok, num_samples=2)
    results = {}
    for impl in ("eager", "sdpa", "flex_attention"):
        model = tiny_model(attn_implementation=impl).train()
        grad_mode = torch.no_grad() if impl == "flex_attention" else torch.enable_grad()
        with grad_mode:  # flex has no backward on CPU (torch 2.13): forward only
            out = model(packed, generator=torch.Generator().manual_seed(5))
        grads = None
        if impl != "flex_attention":
            out.loss.backward()
            grads = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
        results[impl] = (out.loss.detach(), out.action_prediction.detach(), out.image_prediction.detach(), grads)
    ref = results["eager"]
    for impl in ("sdpa", "flex_attention"):
        loss, act, img, grads = results[impl]
        torch.testing.assert_close(loss, ref[0], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(act, ref[1], atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(img, ref[2], atol=1e-5, rtol=1e-4)
        if grads is not None:
            torch.testing.assert_close(grads, ref[3], atol=1e-5, rtol=1e-4)


def _contexts(config, tok, seed=0):
    inputs = random_inputs(config, torch.Generator().manual_seed(seed))
    kw = dict(history_latents=inputs["history_latents"], history_pixels=inputs["history_pixels"])
    return [build_context(config, tok, instruction=INSTRUCTIONS[1], **kw),  # cond
            build_context(config, tok, instruction=INSTRUCTIONS[1], drop_text=True, **kw),  # no-text
            build_context(config, tok, instruction=INSTRUCTIONS[1], drop_vision=True, **kw)], inputs  # no-image


@pytest.mark.parametrize("impl", ["eager", "sdpa"])
def test_cached_chunks_equal_uncached_forward(tok, impl):
    config = tiny_config()
    model = tiny_model(attn_implementation=impl)
    contexts, inputs = _contexts(config, tok)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        prefix = pack(contexts, config)
        cache = model.build_cache(prefix)
        before = [(k.clone(), v.clone()) for k, v in cache.key_values]
        # Step 1: two trajectories per context -> 6 noisy action blocks in one chunk; the second denoising
        # step reuses the packed chunk with new x_t / t.
        x_t = [torch.randn(8, 3, generator=g) for _ in range(6)]
        chunk = pack([[noisy_action_block(config, x, 1.0)] for x in x_t], config, prefix=cache.state,
                     contexts=[0, 0, 1, 1, 2, 2])
        for step in range(2):
            if step:
                x_new = torch.randn(6, 8, 3, generator=g)
                ts = [0.5, 0.5, 0.4, 0.4, 0.3, 0.3]
                chunk = chunk.with_noisy_actions(x_new, torch.tensor(ts))
                repacked = pack([[noisy_action_block(config, x, t)] for x, t in zip(x_new, ts)],
                                config, prefix=cache.state, contexts=[0, 0, 1, 1, 2, 2])
                assert torch.equal(chunk.action_tokens, repacked.action_tokens)
                assert torch.equal(chunk.action_timesteps, repacked.action_timesteps)
            cached = model.forward_chunk(chunk, cache)
            # Each context sees only its own prefix: the chunk runs the grouped (column-skipping) attention.
            assert isinstance(model._attention_mask(chunk.attention_mask, cache.length), GroupedMask)
            full = join(prefix, chunk)
            ref_out = model.forward_packed(full)
            ref_act, _ = model.predictions(ref_out, full)
            torch.testing.assert_close(cached.action_velocity, full.noisy_action_blocks(ref_act), atol=1e-5, rtol=1e-4)
            assert cached.action_velocity.shape == (6, 8, 3)
        for (k0, v0), (k1, v1) in zip(before, cache.key_values):  # the prefix cache is never modified
            assert torch.equal(k0, k1) and torch.equal(v0, v1)
        # Step 2: append the clean plan to contexts 0 and 1 (new contexts 3 and 4), then denoise an image.
        plan = inputs["target_actions"]
        clean = pack([[clean_action_block(config, plan)], [clean_action_block(config, plan)]], config,
                     prefix=cache.state, contexts=[0, 1])
        extended = model.forward_chunk(clean, cache, return_cache=True).cache
        assert extended.length == cache.length + clean.length and extended.num_contexts == 5
        img = pack([[noisy_image_block(config, torch.randn(16, 4, 8, generator=g), 0.8)] for _ in range(3)],
                   config, prefix=extended.state, contexts=[3, 4, 2])
        img = img.with_noisy_latents(img.vae_tokens[img.vae_noisy] * 0.5, 0.6)
        cached = model.forward_chunk(img, extended)
        full = join(join(prefix, clean), img)
        _, ref_img = model.predictions(model.forward_packed(full), full)
        torch.testing.assert_close(cached.image_velocity, ref_img, atol=1e-5, rtol=1e-4)
        assert len(img.noisy_latents(cached.image_velocity, config)) == 3
        assert img.noisy_latents(cached.image_velocity, config)[0].shape == (16, 4, 8)
    with pytest.raises(ValueError, match="prefix"):
        model.forward_chunk(img, cache)


def test_overfits_one_batch(tok):
    config = tiny_config()
    model = tiny_model().train()
    packed = training_batch(config, tok, num_samples=1, condition_dropout=False)
    # 40 steps at lr 1e-2 take the loss from 3.72 to 0.013 (measured; 100 steps at 3e-3 reached 0.0035): a
    # model whose gradients do not reach every input (or reach the wrong ones) stays far above a tenth.
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=0.0)
    losses = []
    for _ in range(40):
        out = model(packed, generator=torch.Generator().manual_seed(0))  # fixed noise: a fixed regression target
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(out.loss.item())
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])


def test_save_load_round_trip_is_bit_identical(tok, tmp_path):
    config = tiny_config()
    model = tiny_model()
    packed = training_batch(config, tok, num_samples=2)
    with torch.no_grad():
        ref = model(packed, generator=torch.Generator().manual_seed(3))
    model.save_pretrained(tmp_path)
    assert (tmp_path / "model.safetensors").exists()
    for cls in (VegaModel, AutoModel):
        loaded = cls.from_pretrained(tmp_path, attn_implementation="eager").eval()
        assert type(loaded) is VegaModel
        with torch.no_grad():
            out = loaded(packed, generator=torch.Generator().manual_seed(3))
        assert torch.equal(out.loss, ref.loss) and torch.equal(out.action_prediction, ref.action_prediction)
        for (n, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
            assert torch.equal(a, b), n


def test_vega_7b_on_meta_device_has_bagel_size_plus_act_expert():
    config = VegaConfig.vega_7b()
    with torch.device("meta"):
        model = VegaModel(config)
    total = sum(p.numel() for p in model.parameters())
    act = sum(p.numel() for n, p in model.named_parameters()
              if ".experts.act." in n or n.startswith(("norm.act", "act2embed", "embed2act", "action_time_embedder")))
    bagel = total - act
    assert abs(bagel - 14.6e9) / 14.6e9 < 0.01, bagel
    assert abs(act - 81e6) / 81e6 < 0.01, act
    layer = model.layers[0].experts["act"]
    assert tuple(layer.q_proj.weight.shape) == (3584, 256) and tuple(layer.o_proj.weight.shape) == (256, 3584)
    assert tuple(layer.k_proj.weight.shape) == (512, 256) and tuple(layer.v_proj.weight.shape) == (512, 256)
    assert tuple(model.layers[0].experts["und"].q_proj.weight.shape) == (3584, 3584)
    assert len(model.vit_model.encoder.layers) == 26 and model.embed_tokens.weight.shape == (152064, 3584)
    assert model.latent_pos_embed.pos_embed.shape == (4096, 3584)
    assert model.vit_pos_embed.pos_embed.shape == (4900, 3584)


@pytest.mark.parametrize("switch", [
    {"planner_expert": "act"}, {"planner_expert": "und"}, {"planner_expert": "gen"},
    {"world_model": "none"}, {"world_model": "plan_end"}, {"world_model": "next_frame"},
    {"world_model": "random_frame"}, {"history_actions": "none"},
    {"history_actions": "interleave", "interleave_length": 3},
])
def test_every_ablation_switch_trains_a_step(tok, switch):
    config = tiny_config(**switch)
    model = tiny_model(**switch).train()
    assert ("act" in model.layers[0].experts) == (config.planner_expert == "act")
    packed = training_batch(config, tok, num_samples=2, condition_dropout=False)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    out = model(packed, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(out.loss) and out.action_loss is not None
    assert (out.image_loss is None) == (config.world_model == "none")
    before = model.act2embed.weight.detach().clone()
    out.loss.backward()
    opt.step()
    assert not torch.equal(before, model.act2embed.weight)


def test_activation_checkpointing_gives_same_gradients(tok):
    config = tiny_config()
    packed = training_batch(config, tok, num_samples=1)
    grads = []
    for ckpt in (False, True):
        model = tiny_model().train()
        if ckpt:
            model.activation_checkpointing_enable()
            assert model.layers[0].gradient_checkpointing
        model(packed, generator=torch.Generator().manual_seed(0)).loss.backward()
        grads.append(torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None]))
    torch.testing.assert_close(grads[0], grads[1])


def test_flow_matching_targets_and_generator(tok):
    config = tiny_config(loss_type="epsilon", image_timestep_shift=3.0)
    model = tiny_model(loss_type="epsilon", image_timestep_shift=3.0)
    packed = training_batch(config, tok, num_samples=1, condition_dropout=False)
    noised, act_target, img_target = model.add_noise(packed, torch.Generator().manual_seed(0))
    x0 = packed.action_tokens[packed.action_noisy]
    t = noised.action_timesteps[packed.action_noisy][:, None]
    # epsilon target: x_t = (1 - t) x0 + t eps  =>  eps = (x_t - (1 - t) x0) / t
    torch.testing.assert_close(act_target, (noised.action_tokens[packed.action_noisy] - (1 - t) * x0) / t)
    assert torch.all(noised.action_timesteps[~packed.action_noisy] == 0)
    assert len(torch.unique(noised.vae_timesteps[packed.vae_noisy])) == 1  # one t per block
    a = model(packed, generator=torch.Generator().manual_seed(1)).loss
    b = model(packed, generator=torch.Generator().manual_seed(1)).loss
    c = model(packed, generator=torch.Generator().manual_seed(2)).loss
    assert torch.equal(a, b) and not torch.equal(a, c)
    out = tiny_model()(packed, generator=torch.Generator().manual_seed(1))
    assert torch.all(out.image_prediction == 0)  # llm2vae is zero-initialised


def test_injected_noise_gives_the_hand_computed_training_loss(tok):
    """forward(noise=...) (for comparing with the release's training loss): x_t = (1 - t) x0 + t eps at the noisy
    tokens only, the velocity target eps - x0, loss = mean over tokens of the channel mean, action + image."""
    config = tiny_config()
    model = tiny_model()
    with torch.no_grad():
        model.llm2vae.weight.normal_(0, 0.2, generator=torch.Generator().manual_seed(0))
    packed = training_batch(config, tok, num_samples=1, condition_dropout=False)
    g = torch.Generator().manual_seed(3)
    n_act, n_vae = int(packed.action_noisy.sum()), int(packed.vae_noisy.sum())
    noise = {"action_t": torch.tensor([0.3]), "action_eps": torch.randn(n_act, 3, generator=g),
             "image_t": torch.tensor([0.8]), "image_eps": torch.randn(n_vae, 64, generator=g)}
    with torch.no_grad():
        out = model(packed, noise=noise)
        acts, vaes = packed.action_tokens.clone(), packed.vae_tokens.clone()
        a0, v0 = acts[packed.action_noisy], vaes[packed.vae_noisy]
        acts[packed.action_noisy] = 0.7 * a0 + 0.3 * noise["action_eps"]
        vaes[packed.vae_noisy] = 0.2 * v0 + 0.8 * noise["image_eps"]
        noised = packed.replace(action_tokens=acts, vae_tokens=vaes,
                                action_timesteps=packed.action_noisy * 0.3, vae_timesteps=packed.vae_noisy * 0.8)
        act_pred, img_pred = model.predictions(model.forward_packed(noised), noised)
    act_loss = ((act_pred - (noise["action_eps"] - a0)) ** 2).mean()
    img_loss = ((img_pred - (noise["image_eps"] - v0)) ** 2).mean()
    torch.testing.assert_close(out.loss, act_loss + img_loss, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(out.action_loss, act_loss, atol=1e-6, rtol=1e-6)
    with pytest.raises(ValueError, match="action_eps"):
        model(packed, noise={**noise, "action_eps": noise["action_eps"][:-1]})


def test_embedding_conventions_hand_computed():
    t = torch.tensor([0.5])
    f = math.exp(-math.log(10000) / 2)
    torch.testing.assert_close(timestep_embedding(t, 4)[0], torch.tensor(
        [math.cos(0.5), math.cos(0.5 * f), math.sin(0.5), math.sin(0.5 * f)]))
    torch.testing.assert_close(sincos_1d(torch.tensor([1.0]), 4)[0].float(),
                               torch.tensor([math.sin(1), math.sin(0.01), math.cos(1), math.cos(0.01)]))
    table = sincos_2d_table(3, 8)
    row, col = 2, 1
    expected = torch.cat([sincos_1d(torch.tensor([col]), 4), sincos_1d(torch.tensor([row]), 4)], 1)[0].float()
    torch.testing.assert_close(table[row * 3 + col], expected)


def test_vit_crop_embedding_matches_siglip_conv_path():
    torch.manual_seed(0)
    config = tiny_config()
    vit = SiglipVisionModel(config.vision_config).eval()
    side = config.vit_max_patches_per_side
    pixels = torch.rand(3, side * 14, side * 14) * 2 - 1
    patches, grid = patchify(pixels, 14)
    with torch.no_grad():
        ours = encode_vit_patches(vit, patches, grid_position_ids(grid, side), torch.tensor([grid]))
        ref = vit(pixel_values=pixels[None]).last_hidden_state[0]  # full-size image: no interpolation needed
    torch.testing.assert_close(ours, ref, atol=1e-5, rtol=1e-4)


def test_act_expert_init():
    model = tiny_model()
    act = model.layers[0].experts["act"]
    assert torch.all(act.q_proj.bias == 0) and 0.01 < act.q_proj.weight.std() < 0.03
    assert torch.all(model.llm2vae.weight == 0)
    # Where the action markers go (und, as in the release) is tested on packed sequences and plans in
    # tests/test_release_conventions.py, and against the authors' code in tests/test_release_parity.py.


@pytest.mark.slow
def test_compiled_flex_forward_matches_eager(tok):
    """The real transformers flex path (torch.compile'd kernel; ~1 min to compile on CPU). The fast
    ``test_backends_agree`` covers the same code with torch's unfused flex kernel."""
    config = tiny_config()
    packed = training_batch(config, tok, num_samples=1)
    with torch.no_grad():
        ref = tiny_model(attn_implementation="eager")(packed, generator=torch.Generator().manual_seed(0))
        out = tiny_model(attn_implementation="flex_attention")(packed, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(out.action_prediction, ref.action_prediction, atol=1e-4, rtol=1e-3)
    torch.testing.assert_close(out.loss, ref.loss, atol=1e-4, rtol=1e-4)
