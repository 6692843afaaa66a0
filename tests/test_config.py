"""VegaConfig: presets, validation messages, serialisation and Auto registration."""

import pytest
from transformers import AutoConfig

import vega_hf  # noqa: F401  (registers the Auto classes)
from vega_hf import VegaConfig, VegaModel
from vega_hf.models.vega.configuration_vega import ACTION_MEAN, ACTION_STD, DEFAULT_INSTRUCTION


def test_7b_preset_geometry():
    c = VegaConfig.vega_7b()
    assert (c.num_hidden_layers, c.num_attention_heads, c.num_key_value_heads, c.head_dim) == (28, 28, 4, 128)
    assert c.rope_parameters["rope_theta"] == 1e6 and c.rms_norm_eps == 1e-6 and c.vocab_size == 152064
    assert (c.und_config.hidden_size, c.und_config.intermediate_size) == (3584, 18944)
    assert (c.gen_config.hidden_size, c.act_config.hidden_size, c.act_config.intermediate_size) == (3584, 256, 1024)
    v = c.vision_config
    assert (v.hidden_size, v.num_hidden_layers, v.intermediate_size, v.patch_size) == (1152, 26, 4304, 14)
    assert c.vit_max_patches_per_side == 70 and c.max_latent_size == 64 and c.latent_token_dim == 64
    assert (c.im_start_token_id, c.im_end_token_id, c.vision_start_token_id, c.vision_end_token_id) == (
        151644, 151645, 151652, 151653)
    assert (c.action_start_token_id, c.action_end_token_id) == (151665, 151666)
    assert tuple(c.action_mean) == ACTION_MEAN and tuple(c.action_std) == ACTION_STD
    assert c.default_instruction == DEFAULT_INSTRUCTION and "{instruction}" in c.prompt_template
    assert (c.text_dropout_prob, c.vision_dropout_prob, c.action_dropout_prob) == (0.3, 0.3, 0.1)
    assert (c.planner_expert, c.world_model, c.history_actions, c.future_frame_index) == ("act", "plan_end", "none", 7)


def test_small_and_tiny_presets():
    s = VegaConfig.small()
    assert s.und_config.hidden_size == 256 and s.num_hidden_layers == 4
    assert s.vae_image_max_size == 256 and s.vit_image_max_size == 224  # 144 + 144 tokens per frame
    t = VegaConfig.tiny(world_model="none")
    assert t.world_model == "none" and t.future_frame_index is None and t.im_start_token_id == 0


@pytest.mark.parametrize("field,value,allowed", [
    ("planner_expert", "vlm", "'act', 'und', 'gen'"),
    ("world_model", "future", "'none', 'plan_end', 'next_frame', 'random_frame'"),
    ("history_actions", "text", "'none', 'interleave'"),
    ("loss_type", "x0", "'velocity', 'epsilon'"),
])
def test_invalid_switch_names_field_and_allowed_values(field, value, allowed):
    with pytest.raises(ValueError, match=f"VegaConfig.{field} must be one of \\[{allowed}\\]"):
        VegaConfig.tiny(**{field: value})


@pytest.mark.parametrize("kwargs,match", [
    ({"interleave_length": 1}, "interleave_length"),
    ({"num_key_value_heads": 3}, "multiple of num_key_value_heads"),
    ({"text_dropout_prob": 1.5}, "text_dropout_prob"),
    ({"action_std": [1.0, 0.0, 1.0]}, "action_std"),
    ({"action_mean": [0.0, 0.0]}, "action_mean"),
    ({"num_hidden_layers": 0}, "num_hidden_layers"),
    ({"act_config": {"hidden_size": 64, "intermediate_size": 8}}, "must not be wider"),
    ({"action_horizon": 40}, "max_action_positions"),
])
def test_invalid_values_raise_clear_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        VegaConfig.tiny(**kwargs)


def test_model_revalidates_a_mutated_config():
    c = VegaConfig.tiny()
    c.world_model = "dream"
    with pytest.raises(ValueError, match="world_model"):
        VegaModel(c)


def test_round_trip_and_auto_config(tmp_path):
    c = VegaConfig.tiny(planner_expert="und", world_model="random_frame", interleave_length=6,
                        history_actions="interleave")
    c.save_pretrained(tmp_path)
    loaded = AutoConfig.from_pretrained(tmp_path)
    strip = lambda d: {k: v for k, v in d.items() if k != "_name_or_path"}  # noqa: E731
    assert type(loaded) is VegaConfig and strip(loaded.to_dict()) == strip(c.to_dict())
    assert loaded.expert_names == ("und", "gen") and loaded.frames_per_sequence == 6
    assert loaded.act_config.hidden_size == 16 and loaded.vision_config.image_size == 112
    assert type(AutoConfig.for_model("vega")) is VegaConfig
