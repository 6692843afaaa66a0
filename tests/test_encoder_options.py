"""The VAE-encoder paths of pipelines/vega/encoders.py: a lone frame in the batched layout gets a batched call's
bits; the one-time check of SingleFramePolicy; the default path is exactly vae_encode. (The options measured and
not kept -- channels-last, oneDNN prepacking, torch.compile, bf16 -- live in benchmarks/bench_encoders.py.)"""

import pytest
import torch
from helpers import tiny_pipeline, tiny_tokenizer, tiny_vae

from vega_hf.models.vega.image_processing import vae_encode
from vega_hf.pipelines.vega.encoders import SingleFramePolicy, batched_layout, encode_frames
from vega_hf.pipelines.vega.frame_cache import feature_context


@pytest.fixture(scope="module")
def vae():
    return tiny_vae()


def pixels(h, w, n=2, seed=0):
    return torch.rand(n, 3, h, w, generator=torch.Generator().manual_seed(seed)) * 2 - 1


@torch.no_grad()
def test_lone_frame_in_the_batched_layout_has_the_batched_bits(vae):
    """512x256: every convolution runs oneDNN at batch 1, and only the layout of the mid-block attention's
    output differs; restrided (single=True), one frame alone equals the same frame in a batch, bit for bit."""
    x = pixels(256, 512)
    batched = encode_frames(vae, x)
    assert torch.equal(encode_frames(vae, x[:1], single=True), batched[:1])
    assert torch.equal(encode_frames(vae, x[1:], single=True), batched[1:])


@torch.no_grad()
def test_policy_pads_where_the_single_path_is_not_exact(vae, monkeypatch):
    """64x32 (under oneDNN's size threshold at batch 1): the probe disagrees, so lone frames stay padded."""
    calls, encode = [], vae.encode
    monkeypatch.setattr(vae, "encode", lambda x, *a, **k: calls.append(x.shape[0]) or encode(x, *a, **k))
    policy, x = SingleFramePolicy(), pixels(32, 64)
    ref = encode_frames(vae, x)
    calls.clear()
    for i in range(2):
        assert torch.equal(policy.encode_one(vae, x[i:i + 1], "small"), ref[i:i + 1])
    assert calls == [2, 1, 2] and policy._exact == {"small": False}
    big, calls[:] = pixels(256, 512), []
    ref = encode_frames(vae, big)
    calls.clear()
    for i in range(2):
        assert torch.equal(policy.encode_one(vae, big[i:i + 1], "big"), ref[i:i + 1])
    assert calls == [2, 1, 1] and policy._exact["big"] is True


@torch.no_grad()
def test_default_path_is_vae_encode_and_the_hooks_go_away(vae):
    x = pixels(32, 64)
    assert torch.equal(encode_frames(vae, x), vae_encode(vae, x))
    with batched_layout(vae.encoder):
        assert torch.equal(encode_frames(vae, x), vae_encode(vae, x))  # batches of 2+ are left as they are
    assert all(not m._forward_hooks for m in vae.encoder.modules())


def test_feature_context_names_the_resampling_conventions(vae):
    """A cache must not serve features resized by another convention (config fields changed in place)."""
    config = tiny_pipeline(tiny_tokenizer()).model.config
    before = feature_context(config, vae)
    config.image_resample = "torch_bicubic_antialias"
    assert feature_context(config, vae) != before
