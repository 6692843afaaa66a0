"""The frame-feature cache (pipelines/vega/frame_cache.py): exact (bit-identical plans), one VAE encode per new
frame along a sliding window, bounded, keyed by content / caller id / model, bypassed when sampling latents."""

import numpy as np
import pytest
import torch
from helpers import frames, tiny_pipeline, tiny_tokenizer, tiny_vae

from vega_hf.models.vega.image_processing import preprocess_frames, vae_encode
from vega_hf.pipelines.vega.frame_cache import FrameFeatureCache, frame_digest

KW = dict(num_inference_steps=3, num_trajectories=2)


@pytest.fixture(scope="module")
def tok():
    return tiny_tokenizer()


@pytest.fixture
def pipe(tok):
    return tiny_pipeline(tok)


def count_encodes(monkeypatch, pipe, rows=None):
    """Wrap ``pipe.vae.encode``: returns the list of (batch size, distinct frames) of every call; with ``rows``
    (a list) also appends the distinct input frames of every call to it."""
    calls, encode = [], pipe.vae.encode

    def wrapper(x, *args, **kwargs):
        distinct = torch.unique(x.flatten(1), dim=0)
        calls.append((x.shape[0], distinct.shape[0]))
        if rows is not None:
            rows.extend(distinct)
        return encode(x, *args, **kwargs)

    monkeypatch.setattr(pipe.vae, "encode", wrapper)
    return calls


def window(seq, start, k=4):
    return seq[start:start + k]


def plan(pipe, scene, seed=0, **kw):
    return pipe([scene], "Turn left.", generator=torch.Generator().manual_seed(seed), **KW, **kw)


def test_batch_sizes_two_and_up_encode_a_frame_to_the_same_bits(pipe):
    """The finding the cache is built on: on CPU a frame encoded alone differs (a different conv backend) from
    the same frame in a batch, while batches of 2, 4 and 8 agree; the cache pads a lone miss to 2."""
    px, _ = preprocess_frames(frames(0, 8), pipe.model.config)
    with torch.no_grad():
        ref = vae_encode(pipe.vae, px)
        assert torch.equal(vae_encode(pipe.vae, px[:4]), ref[:4])
        assert torch.equal(vae_encode(pipe.vae, px[:1].repeat(2, 1, 1, 1))[:1], ref[:1])
        alone = vae_encode(pipe.vae, px[:1])
    assert torch.allclose(alone, ref[:1], atol=1e-5)  # not asserted bit-equal: backend-dependent


def test_sliding_window_is_bit_identical_and_encodes_one_new_frame_per_call(pipe, monkeypatch):
    seq = frames(3, 7)
    off = [plan(pipe, window(seq, i), seed=i) for i in range(4)]
    cache = pipe.enable_frame_cache(max_frames=16)
    rows = []
    calls = count_encodes(monkeypatch, pipe, rows)
    on = []
    for i in range(4):
        before, seen = len(calls), len(rows)
        on.append(plan(pipe, window(seq, i), seed=i))
        if i == 0:
            assert calls[before:] == [(2, 2), (2, 2)]  # the cold call: its 4 frames in two pairs
            continue
        # Every later call encodes exactly one frame, the new one (seq[i + 3]); at this small size a lone frame
        # is padded to a batch of 2 (the first time also probed alone, SingleFramePolicy).
        new_px = preprocess_frames([seq[i + 3]], pipe.model.config)[0].flatten(1)
        assert all(torch.equal(r, new_px[0]) for r in rows[seen:]) and len(rows) > seen
        assert calls[before:] == ([(2, 1), (1, 1)] if i == 1 else [(2, 1)])
    for a, b in zip(off, on):
        assert np.array_equal(a.trajectories, b.trajectories) and np.array_equal(a.actions, b.actions)
        assert np.array_equal(a.selected_index, b.selected_index)
    assert (cache.hits, cache.misses, len(cache)) == (9, 7, 7)


def test_sliding_window_at_a_size_where_a_lone_frame_is_encoded_alone(tok, monkeypatch):
    """VAE input 512x256: every convolution runs oneDNN at batch 1 too, so after the one probe a sliding-window
    call runs the VAE once on one frame (no padding), and the features are still bit-identical to uncached ones
    (hence the plans, which depend on the frames only through them)."""
    big = tiny_pipeline(tok, vae_image_max_size=512, max_latent_size=32)
    seq = frames(11, 6, size=(512, 256))
    off = [big.encode_history([window(seq, i)]) for i in range(3)]
    big.enable_frame_cache(max_frames=8)
    calls = count_encodes(monkeypatch, big)
    on = [big.encode_history([window(seq, i)]) for i in range(3)]
    assert calls == [(2, 2), (2, 2), (2, 1), (1, 1), (1, 1)]  # cold (pairs); probe (padded + alone); alone
    assert all(torch.equal(x, y) for a, b in zip(off, on) for x, y in zip(a, b))


def test_encode_history_matches_uncached_with_batches_and_repeats(pipe):
    seq = frames(4, 6)
    scenes = [window(seq, 0), window(seq, 2), [seq[5]] * 4]  # shared and repeated frames across scenes
    ref = pipe.encode_history(scenes)
    pipe.enable_frame_cache(max_frames=16)
    pipe.encode_history([window(seq, 1)])  # warm part of it
    got = pipe.encode_history(scenes)
    assert all(torch.equal(r, g) for r, g in zip(ref, got))
    assert got[0].dtype == torch.float32 and got[0].device.type == "cpu"


def test_a_call_of_many_frames_gets_the_bits_of_cached_frames(pipe, monkeypatch):
    """A batch of 16 frames gives other bits than batches of 2-8 (oneDNN blocks a large batch differently:
    ~5e-7 on this tiny VAE, ~1e-6 on the embedded one), so the uncached path must not encode a call's 16 frames in
    one batch while the cache encoded them 4 at a time: every frame goes through the VAE in a pair."""
    seq = frames(6, 16)
    scenes = [window(seq, i) for i in range(0, 16, 4)]  # 4 scenes x 4 distinct frames: 16 frames, one call
    calls = count_encodes(monkeypatch, pipe)
    ref = pipe.encode_history(scenes)
    assert calls == [(2, 2)] * 8
    pipe.enable_frame_cache(max_frames=16)
    for scene in scenes:  # each scene's frames encoded by a call of its own (a sliding window's first call)
        pipe.encode_history([scene])
    got = pipe.encode_history(scenes)  # all hits
    assert all(torch.equal(r, g) for r, g in zip(ref, got))


def test_bound_evicts_the_least_recently_used(pipe, monkeypatch):
    seq = frames(5, 8)
    cache = pipe.enable_frame_cache(max_frames=4)
    pipe.encode_history([window(seq, 0)])
    pipe.encode_history([window(seq, 4)])  # 4 more distinct frames: the first 4 are gone
    assert len(cache) == 4
    calls = count_encodes(monkeypatch, pipe)
    pipe.encode_history([window(seq, 4)])
    assert calls == []  # all hits
    pipe.encode_history([window(seq, 0)])
    assert calls == [(2, 2), (2, 2)]  # evicted: encoded again


def test_one_changed_pixel_is_a_miss(pipe, monkeypatch):
    seq = frames(6, 4)
    cache = pipe.enable_frame_cache()
    pipe.encode_history([seq])
    changed = [f.clone() for f in seq]
    changed[2][0, 10, 10] += 1e-3
    calls = count_encodes(monkeypatch, pipe)
    lat, pix = pipe.encode_history([changed])
    assert calls == [(2, 1), (1, 1)] and cache.misses == 5  # padded, and the one probe of the lone path
    pipe.disable_frame_cache()
    ref = pipe.encode_history([changed])
    assert torch.equal(lat, ref[0]) and torch.equal(pix, ref[1])


def test_digest_keys_content_and_format():
    from PIL import Image

    arr = np.zeros((36, 64, 3), np.uint8)
    same, other = arr.copy(), arr.copy()
    other[0, 0, 0] = 1
    assert frame_digest(arr) == frame_digest(same) != frame_digest(other)
    assert frame_digest(Image.fromarray(arr)) == frame_digest(Image.fromarray(same))
    assert frame_digest(torch.zeros(3, 4, 4)) != frame_digest(torch.zeros(3, 4, 4, dtype=torch.float64))
    assert frame_digest(torch.zeros(3, 4, 4)) != frame_digest(torch.zeros(3, 2, 8))


def test_caller_ids_are_used(pipe, monkeypatch):
    seq = frames(7, 5)
    ids = {id(f): f"t{i}" for i, f in enumerate(seq)}
    cache = pipe.enable_frame_cache(key=lambda f: ids.get(id(f)))
    pipe.encode_history([window(seq, 0)])
    assert {k[1] for k in cache._entries} == {("id", f"t{i}") for i in range(4)}
    calls = count_encodes(monkeypatch, pipe)
    impostor = torch.zeros_like(seq[0])
    ids[id(impostor)] = "t0"  # the caller says it is frame t0: its id wins over its content
    lat, _ = pipe.encode_history([[impostor, *seq[1:4]]])
    assert calls == [] and torch.equal(lat[0, 0], cache._entries[next(iter(cache._entries))][0])


def test_cache_is_keyed_on_the_model(pipe, tok, monkeypatch):
    seq = frames(8, 4)
    cache = pipe.enable_frame_cache()
    pipe.encode_history([seq])
    other = tiny_pipeline(tok)
    other.vae = tiny_vae(seed=1)  # another VAE, same sizes
    other.frame_cache = cache  # shared on purpose: must not serve the first VAE's latents
    calls = count_encodes(monkeypatch, other)
    lat, _ = other.encode_history([seq])
    assert calls == [(2, 2), (2, 2)] and len(cache) == 8
    other.disable_frame_cache()
    assert torch.equal(lat, other.encode_history([seq])[0])


def test_sampled_history_latents_bypass_the_cache(pipe, monkeypatch):
    seq = frames(9, 4)
    cache = pipe.enable_frame_cache()
    plan(pipe, seq)
    calls = count_encodes(monkeypatch, pipe)
    a = plan(pipe, seq, seed=1, sample_history_latents=True)
    assert calls == [(4, 4)] and (cache.hits, cache.misses) == (0, 4)  # sampled: one batch, not pairs
    pipe.disable_frame_cache()
    b = plan(pipe, seq, seed=1, sample_history_latents=True)
    assert np.array_equal(a.trajectories, b.trajectories)


def test_bad_bound():
    with pytest.raises(ValueError, match="max_frames"):
        FrameFeatureCache(0)
