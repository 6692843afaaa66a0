"""The VLA baseline: a real ``transformers`` ``Qwen2_5_VLForConditionalGeneration`` reads the 4 history frames and
the instruction (the Vega tokenizer, with Qwen's vision tokens added); an MLP on the last token's hidden state
(and, by default, the 3 past ego deltas: the Vega sim recipe's model gets them too) regresses the 8 future steps
as normalised deltas, in Vega's action space (:mod:`vega_hf.models.vega.action_space`), so the loss is the same
target Vega's action expert denoises, and the plan is decoded by the same function.

    model = VlaBaselineModel(config).attach_tokenizer(tok); poses = model.plan(frames, "Turn left.", past_actions)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from transformers import PreTrainedModel, Qwen2_5_VLForConditionalGeneration
from transformers.utils import ModelOutput

from ...data.schema import NUM_HISTORY, PLAN_SLICE
from ...utils.poses import past_actions_from_poses
from ..vega import action_space
from .configuration_vla import VISION_TOKENS, VlaBaselineConfig


def prepare_tokenizer(tokenizer):
    """``tokenizer`` with Qwen2.5-VL's image / video pad tokens added as special tokens when missing."""
    missing = [t for t in VISION_TOKENS if tokenizer.convert_tokens_to_ids(t) in (None, tokenizer.unk_token_id)]
    if missing:
        tokenizer.add_special_tokens({"additional_special_tokens": missing})
    return tokenizer


def token_ids(tokenizer) -> dict:
    """The ids Qwen2_5_VLConfig needs (and ``vocab_size``) from a prepared tokenizer."""
    names = ("<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>", *VISION_TOKENS)
    return {n: tokenizer.convert_tokens_to_ids(n) for n in names} | {"vocab_size": len(tokenizer)}


@dataclass
class VlaOutput(ModelOutput):
    loss: torch.Tensor | None = None
    actions: torch.Tensor | None = None  # (B, T, 3) normalised deltas


class VlaBaselineModel(PreTrainedModel):
    """Qwen2.5-VL + planning head. ``save_pretrained`` / ``from_pretrained`` (safetensors) also write / read the
    attached tokenizer (``tokenizer/``), so a reloaded model plans by itself."""

    config_class = VlaBaselineConfig
    base_model_prefix = "vla"
    main_input_name = "input_ids"

    def __init__(self, config: VlaBaselineConfig):
        super().__init__(config)
        self.vlm = Qwen2_5_VLForConditionalGeneration(config.vlm_config)
        width = config.vlm_config.text_config.hidden_size
        extra = (config.num_history_frames - 1) * config.action_dim if config.use_past_actions else 0
        self.head = nn.Sequential(nn.Linear(width + extra, config.head_hidden), nn.GELU(),
                                  nn.Linear(config.head_hidden, config.action_horizon * config.action_dim))
        self.tokenizer = None
        self.post_init()

    def _init_weights(self, module):
        if isinstance(module, nn.Linear) and any(module is m for m in self.head):
            nn.init.normal_(module.weight, std=0.02)
            nn.init.zeros_(module.bias)

    def attach_tokenizer(self, tokenizer) -> VlaBaselineModel:
        self.tokenizer = tokenizer
        return self

    # ------------------------------------------------------------------------------------------ inputs
    def encode(self, frames, instructions) -> dict:
        """Model inputs of a batch: ``frames`` B lists of history PIL images, ``instructions`` B strings. Each
        frame becomes ``<|vision_start|>`` + its merged-patch ``<|image_pad|>`` tokens + ``<|vision_end|>``,
        then the instruction's tokens; right-padded."""
        from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import (
            Qwen2VLImageProcessorPil,
        )

        tok, (w, h) = self.tokenizer, self.config.image_size
        proc = Qwen2VLImageProcessorPil(min_pixels=w * h, max_pixels=w * h)
        images = [im.convert("RGB").resize((w, h)) for fs in frames for im in fs]
        vision = proc(images=images, return_tensors="pt")
        ids = token_ids(tok)
        merge = self.config.vlm_config.vision_config.spatial_merge_size ** 2
        per_image = [ids["<|vision_start|>"], *[ids["<|image_pad|>"]] * (int(vision["image_grid_thw"][0].prod()) // merge),
                     ids["<|vision_end|>"]]
        seqs = [per_image * len(fs) + tok(text, add_special_tokens=False)["input_ids"][:self.config.max_instruction_tokens]
                for fs, text in zip(frames, instructions)]
        length = max(map(len, seqs))
        input_ids = torch.full((len(seqs), length), ids["<|endoftext|>"], dtype=torch.long)
        mask = torch.zeros_like(input_ids)
        for row, seq in enumerate(seqs):
            input_ids[row, :len(seq)], mask[row, :len(seq)] = torch.tensor(seq), 1
        return {"input_ids": input_ids, "attention_mask": mask, "pixel_values": vision["pixel_values"],
                "image_grid_thw": vision["image_grid_thw"]}

    def forward(self, input_ids, attention_mask, pixel_values, image_grid_thw, past_actions=None, labels=None):
        """``past_actions`` (B, K-1, 3) normalised past deltas; ``labels`` (B, T, 3) normalised targets (MSE)."""
        hidden = self.vlm.model(input_ids=input_ids, attention_mask=attention_mask, pixel_values=pixel_values,
                                image_grid_thw=image_grid_thw).last_hidden_state
        last = attention_mask.sum(1) - 1  # right padding: the instruction's last token
        features = hidden[torch.arange(hidden.shape[0]), last]
        if self.config.use_past_actions:
            features = torch.cat([features, past_actions.flatten(1).to(features.dtype)], -1)
        actions = self.head(features).view(-1, self.config.action_horizon, self.config.action_dim)
        loss = None if labels is None else nn.functional.mse_loss(actions, labels.to(actions.dtype))
        return VlaOutput(loss=loss, actions=actions)

    # ------------------------------------------------------------------------------------------ planning
    @torch.no_grad()
    def plan(self, frames, instruction, past_actions=None) -> np.ndarray:
        """Poses (x, y, heading) of the 8 future steps in the ego frame: (8, 3) for one example (``frames`` a
        list of PIL images, ``instruction`` a string), (B, 8, 3) for a batch (lists of both). ``past_actions``:
        the raw past ego deltas, (K-1, 3) or (B, K-1, 3) (:func:`vega_hf.utils.poses.past_actions_from_poses`)."""
        single = isinstance(instruction, str)
        frames, instructions = ([frames], [instruction]) if single else (frames, list(instruction))
        past = None if past_actions is None else torch.as_tensor(np.asarray(past_actions), dtype=torch.float64)
        if past is not None and past.ndim == 2:
            past = past[None]
        if self.config.use_past_actions and past is None:
            raise ValueError("past_actions: this model reads the past ego deltas; pass them")
        normed = None if past is None else action_space.normalise(past, self.config).float()
        out = self(**self.encode(frames, instructions), past_actions=normed)
        poses = action_space.actions_to_plan(out.actions.double().cpu(), self.config, past)
        poses = poses.numpy()
        return poses[0] if single else poses

    # ------------------------------------------------------------------------------------------ folders
    def save_pretrained(self, save_directory, *args, **kwargs):
        super().save_pretrained(save_directory, *args, **kwargs)
        if self.tokenizer is not None:
            self.tokenizer.save_pretrained(str(Path(save_directory) / "tokenizer"))

    @classmethod
    def from_pretrained(cls, path, *args, **kwargs):
        model = super().from_pretrained(path, *args, **kwargs)
        folder = Path(path) / "tokenizer"
        if folder.is_dir():
            from transformers import AutoTokenizer

            model.attach_tokenizer(AutoTokenizer.from_pretrained(str(folder)))
        return model


def example_item(example, config: VlaBaselineConfig) -> dict:
    """The training / planning inputs of one row of the example schema: frames, instruction, raw past deltas
    (K-1, 3) and the normalised target actions (T, 3)."""
    poses = np.asarray(example["poses"], dtype=np.float64)
    past = past_actions_from_poses(poses[:NUM_HISTORY])
    target = action_space.plan_to_actions(poses[PLAN_SLICE], config, past)
    return {"frames": list(example["history_images"]), "instruction": example["instruction"], "past": past,
            "target": target}


class VlaPlanner:
    """The evaluation runner's planner protocol for the VLA (:mod:`vega_hf.eval.baselines`): deterministic, so
    the N plans asked for are N copies of the one plan."""

    def __init__(self, model: VlaBaselineModel):
        self.model = model.eval()

    def __call__(self, examples, instructions, num_trajectories: int = 1):
        items = [example_item(ex, self.model.config) for ex in examples]
        poses = self.model.plan([it["frames"] for it in items], list(instructions), np.stack([it["past"] for it in items]))
        return np.repeat(poses[:, None], int(num_trajectories), axis=1)
