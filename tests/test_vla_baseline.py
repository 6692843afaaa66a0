"""The VLA baseline (issue 20, arm 5): the real transformers Qwen2.5-VL class with our tokenizer, bit-identical plans
after save / reload, training lowers the loss on a fixed batch, and its loop resumes exactly."""

import json

import numpy as np
import pytest
import torch

from vega_hf.models.vega.tokenization import offline_tokenizer
from vega_hf.models.vla_baseline import (
    VlaBaselineConfig,
    VlaBaselineModel,
    VlaPlanner,
    VlaTrainSettings,
    train_vla,
)
from vega_hf.models.vla_baseline.configuration_vla import (
    VISION_TOKENS,
    tiny_qwen2_5_vl_config,
)
from vega_hf.models.vla_baseline.modeling_vla import prepare_tokenizer, token_ids
from vega_hf.models.vla_baseline.training_vla import _batch
from vega_hf.testing_utils import synthetic_rows
from vega_hf.utils.poses import past_actions_from_poses


@pytest.fixture(scope="module")
def rows():
    return synthetic_rows(4)


def _model(seed=0):
    tok = prepare_tokenizer(offline_tokenizer(320))
    torch.manual_seed(seed)
    # The paper's action space (mean prior): non-zero targets on the synthetic constant-curvature rows.
    config = VlaBaselineConfig(vlm=tiny_qwen2_5_vl_config(token_ids(tok)), image_size=(56, 28), head_hidden=32)
    return VlaBaselineModel(config).attach_tokenizer(tok)


@pytest.fixture(scope="module")
def model():
    return _model()


def test_real_qwen2_5_vl_class_with_our_tokenizer(model):
    from transformers import Qwen2_5_VLForConditionalGeneration

    assert type(model.vlm) is Qwen2_5_VLForConditionalGeneration
    ids = token_ids(model.tokenizer)
    assert all(isinstance(ids[t], int) for t in VISION_TOKENS)  # added as special tokens: Vega's has none
    assert model.vlm.config.image_token_id == ids["<|image_pad|>"]
    assert model.vlm.config.text_config.vocab_size == len(model.tokenizer)


def test_save_reload_gives_bit_identical_plans(model, rows, tmp_path):
    examples = list(rows)
    before = VlaPlanner(model)(examples, [ex["instruction"] for ex in examples], 2)
    assert before.shape == (4, 2, 8, 3) and np.isfinite(before).all()
    model.save_pretrained(str(tmp_path))
    assert (tmp_path / "model.safetensors").is_file() and (tmp_path / "tokenizer").is_dir()
    again = VlaBaselineModel.from_pretrained(str(tmp_path))
    after = VlaPlanner(again)(examples, [ex["instruction"] for ex in examples], 2)
    np.testing.assert_array_equal(before, after)
    past = past_actions_from_poses(np.asarray(examples[0]["poses"])[:4])
    single = again.plan(examples[0]["history_images"], examples[0]["instruction"], past)
    np.testing.assert_allclose(single, after[0, 0], atol=1e-5)  # alone vs in a padded batch: float noise only


def test_training_steps_lower_the_loss_on_a_fixed_batch(rows):
    model = _model(1).train()
    batch = _batch(model, rows, [0, 1, 2, 3])
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(6):
        loss = model(**batch).loss
        losses.append(float(loss.detach()))
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
    # measured 0.82 -> 0.25 over the 6 steps (0.30 of the first); the bound leaves slack
    assert losses[-1] < 0.6 * losses[0], losses


def test_training_loop_resumes_exactly(rows, tmp_path):
    settings = {"steps": 2, "batch_size": 2, "lr": 3e-3, "checkpoint_every": 1, "log_every": 1}
    straight = train_vla(_model(), rows, VlaTrainSettings(**settings, output_dir=str(tmp_path / "a")))
    out = str(tmp_path / "b")
    first = train_vla(_model(), rows, VlaTrainSettings(**settings, output_dir=out), should_stop=lambda step: step == 1)
    assert first["stopped_early"] and first["step"] == 1 and (tmp_path / "b" / "checkpoint" / "model.safetensors").is_file()
    resumed = train_vla(_model(), rows, VlaTrainSettings(**settings, output_dir=out))
    assert resumed["step"] == 2 and not resumed["stopped_early"]
    steps = [json.loads(line)["step"] for line in (tmp_path / "b" / "train_log.jsonl").read_text().splitlines()]
    assert steps == [1, 2]
    a = VlaBaselineModel.from_pretrained(straight["model_dir"]).state_dict()
    b = VlaBaselineModel.from_pretrained(resumed["model_dir"]).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
