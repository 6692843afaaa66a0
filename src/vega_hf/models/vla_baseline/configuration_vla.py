"""Configuration of the VLA baseline: a (tiny) ``Qwen2_5_VLConfig``, the image size and the action space."""

from __future__ import annotations

from transformers import PretrainedConfig, Qwen2_5_VLConfig

# Tokens Qwen2.5-VL needs that the Vega tokenizer lacks (added as special tokens by `prepare_tokenizer`).
VISION_TOKENS = ("<|image_pad|>", "<|video_pad|>")
# The sim recipe's action space (recipes/configs/sim_vega.yaml): the VLA regresses the same normalised targets.
SIM_ACTION_SPACE = {"action_prior": "constant_velocity", "action_dx_knee": 2.0,
                    "action_mean": [2.48, 0.0126, 0.0106], "action_std": [0.87, 0.0655, 0.0563]}


def tiny_qwen2_5_vl_config(token_ids: dict, hidden_size: int = 32, layers: int = 1, heads: int = 2,
                           vision_hidden: int = 32, vision_depth: int = 1) -> dict:
    """A small ``Qwen2_5_VLConfig`` as a dict, for a tokenizer with the ids ``token_ids`` (token -> id, with
    ``vocab_size``). mrope splits head_dim / 2 rotary pairs over (time, height, width) as Qwen's 16/24/24 does."""
    half = hidden_size // heads // 2
    section = [half - 2 * (3 * half // 8), 3 * half // 8, 3 * half // 8]
    text = {"vocab_size": token_ids["vocab_size"], "hidden_size": hidden_size, "intermediate_size": 4 * hidden_size,
            "num_hidden_layers": layers, "num_attention_heads": heads, "num_key_value_heads": max(1, heads // 2),
            "max_position_embeddings": 2048, "pad_token_id": token_ids["<|endoftext|>"],
            "bos_token_id": token_ids["<|im_start|>"], "eos_token_id": token_ids["<|im_end|>"],
            "rope_parameters": {"rope_type": "default", "rope_theta": 10000.0, "mrope_section": section}}
    vision = {"depth": vision_depth, "hidden_size": vision_hidden, "intermediate_size": 2 * vision_hidden,
              "num_heads": 2, "out_hidden_size": hidden_size, "patch_size": 14, "spatial_merge_size": 2,
              "temporal_patch_size": 2, "fullatt_block_indexes": list(range(vision_depth)), "window_size": 56}
    return Qwen2_5_VLConfig(
        text_config=text, vision_config=vision, image_token_id=token_ids["<|image_pad|>"],
        video_token_id=token_ids["<|video_pad|>"], vision_start_token_id=token_ids["<|vision_start|>"],
        vision_end_token_id=token_ids["<|vision_end|>"]).to_dict()


class VlaBaselineConfig(PretrainedConfig):
    """The VLA baseline: ``vlm`` (a ``Qwen2_5_VLConfig`` dict), the history frames' size (multiples of 28 =
    patch 14 x merge 2), the planning head's width, and the action space (the fields of
    :mod:`vega_hf.models.vega.action_space`: targets normalised as Vega's are)."""

    model_type = "vega_vla_baseline"

    def __init__(self, vlm: dict | None = None, image_size=(112, 56), head_hidden: int = 256,
                 num_history_frames: int = 4, action_horizon: int = 8, action_dim: int = 3,
                 use_past_actions: bool = True, max_instruction_tokens: int = 64, action_prior: str = "mean",
                 action_dx_knee: float | None = None, action_mean=(2.2210, 0.0126, 0.0106),
                 action_std=(1.4761, 0.0655, 0.0563), **kwargs):
        self.vlm = dict(vlm or {})
        self.image_size = [int(v) for v in image_size]
        if any(v % 28 for v in self.image_size):
            raise ValueError(f"image_size must be multiples of 28 (patch 14 x merge 2), got {self.image_size}")
        if action_prior == "constant_velocity" and not use_past_actions:
            raise ValueError("action_prior='constant_velocity' needs the past actions (use_past_actions=True)")
        self.head_hidden, self.num_history_frames = int(head_hidden), int(num_history_frames)
        self.action_horizon, self.action_dim = int(action_horizon), int(action_dim)
        self.use_past_actions, self.max_instruction_tokens = bool(use_past_actions), int(max_instruction_tokens)
        self.action_prior, self.action_dx_knee = action_prior, action_dx_knee
        self.action_mean, self.action_std = list(action_mean), list(action_std)
        super().__init__(**kwargs)

    @property
    def vlm_config(self) -> Qwen2_5_VLConfig:
        return Qwen2_5_VLConfig(**self.vlm)
