"""The embedded model's own tokenizer and VAE builders (tiny runs)."""

from __future__ import annotations

import torch

from vega_hf.models.vega.configuration_vega import SPECIAL_TOKENS, VegaConfig
from vega_hf.models.vega.image_processing import vae_encode
from vega_hf.models.vega.tokenization import check_tokenizer, tokenize_prompt
from vega_hf.training.assets import frame_pool, instruction_corpus, psnr, sim_vae, train_sim_tokenizer, train_vae
from vega_hf.testing_utils import synthetic_rows


def test_sim_tokenizer_has_markers_first_and_round_trips(tmp_path):
    from transformers import AutoTokenizer

    texts = ["Turn left at the intersection.", "Stop the car.", "Speed up a bit.", "Stop the car."]
    assert len(instruction_corpus(texts)) == 2 * 4  # 3 distinct + the default instruction, alone and in the prompt
    tok = train_sim_tokenizer(texts, vocab_size=400)
    assert [tok.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS.values()] == list(range(7))
    tok.save_pretrained(tmp_path)
    again = AutoTokenizer.from_pretrained(tmp_path)
    cfg = VegaConfig.tiny(vocab_size=400)
    check_tokenizer(cfg, again)
    ids, truncated = tokenize_prompt(cfg, again, "Turn left at the intersection.")
    assert ids[0] == cfg.im_start_token_id and ids[-1] == cfg.im_end_token_id and not truncated
    assert "Turn left at the intersection." in again.decode(ids[1:-1])


def test_sim_vae_trains_and_normalises_its_latents():
    torch.set_num_threads(1)
    frames = frame_pool(synthetic_rows(2), max_size=64, max_frames=16)
    assert frames.shape == (16, 3, 32, 64) and frames.dtype == torch.uint8
    vae = sim_vae((8, 8, 16, 16))
    before = psnr(vae, frames)
    vae, history = train_vae(frames, steps=6, batch_size=4, lr=3e-3, block_out_channels=(8, 8, 16, 16), log_every=3,
                             vae=vae)
    assert [h["step"] for h in history] == [3, 6]
    assert psnr(vae, frames) > before  # random frames: little to learn, but it does learn
    with torch.no_grad():
        z = vae_encode(vae, frames[:16].float() / 127.5 - 1)  # scale * (z - shift) with the fitted statistics
    assert abs(float(z.mean())) < 1e-3 and abs(float(z.std()) - 1) < 1e-2
    assert vae.config.latent_channels == 16 and 2 ** (len(vae.config.block_out_channels) - 1) == 8
