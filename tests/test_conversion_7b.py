"""The real geometry on the meta device: the key names and shapes of the BAGEL-7B-MoT and Vega releases (written
out here from architecture.md §2, §3, §9) map one-to-one onto ``VegaModel(VegaConfig.vega_7b())``; the config
built from the release JSONs is the 7B preset; the FLUX VAE names map onto diffusers' FLUX AutoencoderKL."""

from __future__ import annotations

import pytest
import torch

from vega_hf import VegaConfig, VegaModel
from vega_hf.conversion.keys import build_plan, is_fresh, map_key, target_shape
from vega_hf.conversion.release import build_config
from vega_hf.conversion.vae import bfl_to_diffusers_key, bfl_vae_config

H, MLP, LAYERS, HEADS, KV, D, VOCAB = 3584, 18944, 28, 28, 4, 128, 152064
VIT_H, VIT_MLP, VIT_LAYERS, PATCH, VIT_SIDE = 1152, 4304, 26, 14, 70
ACT_H, ACT_MLP = 256, 1024
QWEN_IDS = dict(pad_token_id=151643, im_start_token_id=151644, im_end_token_id=151645,
                vision_start_token_id=151652, vision_end_token_id=151653, action_start_token_id=151665,
                action_end_token_id=151666)


def release_shapes(layout: str) -> dict[str, tuple[int, ...]]:
    """Every tensor of ``ema.safetensors`` (BAGEL) or of the Vega release, with its shape (§9)."""
    lm = "language_model.model."
    out = {lm + "embed_tokens.weight": (VOCAB, H), "language_model.lm_head.weight": (VOCAB, H)}
    experts = {"": (H, MLP), "_moe_gen": (H, MLP)}
    if layout == "vega":
        experts["_moe_act"] = (ACT_H, ACT_MLP)
    for s, (w, m) in experts.items():
        out[f"{lm}norm{s}.weight"] = (w,)
        for i in range(LAYERS):
            p = f"{lm}layers.{i}."
            out.update({f"{p}self_attn.q_proj{s}.weight": (HEADS * D, w), f"{p}self_attn.q_proj{s}.bias": (HEADS * D,),
                        f"{p}self_attn.k_proj{s}.weight": (KV * D, w), f"{p}self_attn.k_proj{s}.bias": (KV * D,),
                        f"{p}self_attn.v_proj{s}.weight": (KV * D, w), f"{p}self_attn.v_proj{s}.bias": (KV * D,),
                        f"{p}self_attn.o_proj{s}.weight": (w, HEADS * D), f"{p}self_attn.q_norm{s}.weight": (D,),
                        f"{p}self_attn.k_norm{s}.weight": (D,), f"{p}mlp{s}.gate_proj.weight": (m, w),
                        f"{p}mlp{s}.up_proj.weight": (m, w), f"{p}mlp{s}.down_proj.weight": (w, m),
                        f"{p}input_layernorm{s}.weight": (w,), f"{p}post_attention_layernorm{s}.weight": (w,)})
    v = "vit_model.vision_model."
    out.update({v + "embeddings.patch_embedding.weight": (VIT_H, 3 * PATCH * PATCH),
                v + "embeddings.patch_embedding.bias": (VIT_H,),
                v + "embeddings.position_embedding.weight": (VIT_SIDE**2, VIT_H),
                v + "post_layernorm.weight": (VIT_H,), v + "post_layernorm.bias": (VIT_H,)})
    for i in range(VIT_LAYERS):
        p = f"{v}encoder.layers.{i}."
        for n in ("q_proj", "k_proj", "v_proj", "out_proj"):
            out.update({f"{p}self_attn.{n}.weight": (VIT_H, VIT_H), f"{p}self_attn.{n}.bias": (VIT_H,)})
        out.update({p + "mlp.fc1.weight": (VIT_MLP, VIT_H), p + "mlp.fc1.bias": (VIT_MLP,),
                    p + "mlp.fc2.weight": (VIT_H, VIT_MLP), p + "mlp.fc2.bias": (VIT_H,)})
        for n in ("layer_norm1", "layer_norm2"):
            out.update({f"{p}{n}.weight": (VIT_H,), f"{p}{n}.bias": (VIT_H,)})
    linear = lambda name, o, i: {f"{name}.weight": (o, i), f"{name}.bias": (o,)}  # noqa: E731
    out.update({**linear("connector.fc1", H, VIT_H), **linear("connector.fc2", H, H),
                "vit_pos_embed.pos_embed": (VIT_SIDE**2, H), **linear("time_embedder.mlp.0", H, 256),
                **linear("time_embedder.mlp.2", H, H), **linear("vae2llm", H, 64), **linear("llm2vae", 64, H),
                "latent_pos_embed.pos_embed": (4096, H)})
    if layout == "vega":
        out.update({**linear("act2embed", ACT_H, 3), **linear("embed2act", 3, ACT_H),
                    **linear("action_time_embedder.mlp.0", ACT_H, 256),
                    **linear("action_time_embedder.mlp.2", ACT_H, ACT_H), "action_pos_embed.pos_embed": (32, ACT_H)})
    return out


def flux_bfl_shapes() -> dict[str, tuple[int, ...]]:
    """The BFL names and shapes of FLUX.1's ``ae.safetensors`` (ch 128, mult 1-2-4-4, 2 blocks, 16 latents)."""
    out, ch = {}, [128, 256, 512, 512]

    def res(p, i, o):
        out.update({p + "norm1.weight": (i,), p + "norm1.bias": (i,), p + "conv1.weight": (o, i, 3, 3),
                    p + "conv1.bias": (o,), p + "norm2.weight": (o,), p + "norm2.bias": (o,),
                    p + "conv2.weight": (o, o, 3, 3), p + "conv2.bias": (o,)})
        if i != o:
            out.update({p + "nin_shortcut.weight": (o, i, 1, 1), p + "nin_shortcut.bias": (o,)})

    def mid(p, c):
        res(p + "mid.block_1.", c, c)
        res(p + "mid.block_2.", c, c)
        for n in ("norm",):
            out.update({f"{p}mid.attn_1.{n}.weight": (c,), f"{p}mid.attn_1.{n}.bias": (c,)})
        for n in ("q", "k", "v", "proj_out"):
            out.update({f"{p}mid.attn_1.{n}.weight": (c, c, 1, 1), f"{p}mid.attn_1.{n}.bias": (c,)})

    out.update({"encoder.conv_in.weight": (128, 3, 3, 3), "encoder.conv_in.bias": (128,)})
    c = 128
    for i, o in enumerate(ch):
        for j in range(2):
            res(f"encoder.down.{i}.block.{j}.", c, o)
            c = o
        if i < 3:
            out.update({f"encoder.down.{i}.downsample.conv.weight": (o, o, 3, 3),
                        f"encoder.down.{i}.downsample.conv.bias": (o,)})
    mid("encoder.", 512)
    out.update({"encoder.norm_out.weight": (512,), "encoder.norm_out.bias": (512,),
                "encoder.conv_out.weight": (32, 512, 3, 3), "encoder.conv_out.bias": (32,),
                "decoder.conv_in.weight": (512, 16, 3, 3), "decoder.conv_in.bias": (512,)})
    mid("decoder.", 512)
    c = 512
    for i in reversed(range(4)):
        for j in range(3):
            res(f"decoder.up.{i}.block.{j}.", c, ch[i])
            c = ch[i]
        if i > 0:
            out.update({f"decoder.up.{i}.upsample.conv.weight": (c, c, 3, 3),
                        f"decoder.up.{i}.upsample.conv.bias": (c,)})
    out.update({"decoder.norm_out.weight": (128,), "decoder.norm_out.bias": (128,),
                "decoder.conv_out.weight": (3, 128, 3, 3), "decoder.conv_out.bias": (3,)})
    return out


@pytest.fixture(scope="module")
def target():
    with torch.device("meta"):
        model = VegaModel(VegaConfig.vega_7b())
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


@pytest.mark.parametrize("layout", ["bagel", "vega"])
def test_release_keys_map_one_to_one_onto_the_7b_model(target, layout):
    source = release_shapes(layout)
    plan = build_plan(source, target, layout, vit_layers=VIT_LAYERS)  # raises on any mismatch
    assert not plan.dropped and len(plan.renames) == len(source)
    assert len({r.target for r in plan.renames.values()}) == len(source)
    if layout == "vega":
        assert plan.fresh == [] and len(source) == len(target)
    else:
        assert plan.fresh == [k for k in target if is_fresh(k)]
        fresh = sum(torch.Size(target[k]).numel() for k in plan.fresh)
        assert abs(fresh - 81e6) / 81e6 < 0.01  # "about 81 M" new parameters (architecture.md §2)
    for t, rename in plan.renames.items():
        assert target_shape(rename, source[rename.source], target[t]) == target[t]
    patch = plan.renames["vit_model.embeddings.patch_embedding.weight"]
    assert patch.transform == "linear_to_conv_patch" and target[patch.target] == (VIT_H, 3, PATCH, PATCH)
    assert map_key("language_model.model.layers.27.mlp_moe_gen.down_proj.weight", layout, VIT_LAYERS).target == \
        "layers.27.experts.gen.mlp.down_proj.weight"


def test_release_json_builds_the_7b_preset(target):
    llm = dict(hidden_size=H, intermediate_size=MLP, num_hidden_layers=LAYERS, num_attention_heads=HEADS,
               num_key_value_heads=KV, vocab_size=VOCAB, rope_theta=1000000.0, rms_norm_eps=1e-6,
               max_position_embeddings=32768, hidden_act="silu", tie_word_embeddings=False, model_type="qwen2")
    vit = dict(hidden_size=VIT_H, intermediate_size=VIT_MLP, num_hidden_layers=27, num_attention_heads=16,
               image_size=980, patch_size=PATCH, model_type="siglip_vision_model")
    vae = bfl_vae_config(flux_bfl_shapes())
    ref = VegaConfig.vega_7b()
    for layout in ("bagel", "vega"):
        cfg = build_config(llm, vit, release_shapes(layout), vae, QWEN_IDS, layout)
        with torch.device("meta"):
            got = {k: tuple(v.shape) for k, v in VegaModel(cfg).state_dict().items()}
        assert got == target
        mine, want = cfg.to_dict(), ref.to_dict()
        for key in ("vision_config", "und_config", "gen_config", "act_config"):
            mine[key] = {k: v for k, v in mine[key].items() if k in ("hidden_size", "intermediate_size",
                         "num_hidden_layers", "num_attention_heads", "image_size", "patch_size", "hidden_act")}
            want[key] = {k: v for k, v in want[key].items() if k in mine[key]}
        # The one field a conversion sets apart from the preset: the release's default instruction, which ends
        # with a space (issue 16; conversion.release.RELEASE_CONVENTIONS).
        assert mine.pop("default_instruction") == want.pop("default_instruction") + " "
        assert mine == want


def test_flux_vae_names_map_onto_diffusers_flux_autoencoder():
    from diffusers import AutoencoderKL

    shapes = flux_bfl_shapes()
    config = bfl_vae_config(shapes)
    assert config["block_out_channels"] == [128, 256, 512, 512] and config["layers_per_block"] == 2
    assert config["latent_channels"] == 16 and not config["use_quant_conv"] and not config["use_post_quant_conv"]
    with torch.device("meta"):
        sd = {k: tuple(v.shape) for k, v in AutoencoderKL(**config).state_dict().items()}
    mapped = {bfl_to_diffusers_key(k, 4): v for k, v in shapes.items()}
    assert set(mapped) == set(sd)
    for k, shape in mapped.items():
        assert sd[k] == (shape[:2] if len(sd[k]) == 2 else shape), k
    assert bfl_to_diffusers_key("decoder.up.0.block.2.nin_shortcut.weight", 4) == \
        "decoder.up_blocks.3.resnets.2.conv_shortcut.weight"
    assert bfl_to_diffusers_key("decoder.up.3.upsample.conv.bias", 4) == "decoder.up_blocks.0.upsamplers.0.conv.bias"
