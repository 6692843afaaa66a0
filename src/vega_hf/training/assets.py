"""The two components the embedded sim model cannot borrow (no Qwen tokenizer, no FLUX VAE offline), built
from InstructScene-Sim itself:

- :func:`train_sim_tokenizer`: a byte-level BPE (Qwen2 normaliser / pre-tokeniser, special tokens at ids 0..6)
  trained on the prompt template filled with every instruction of the training rows, plus the bare
  instructions and the default instruction;
- :func:`train_vae`: a small diffusers ``AutoencoderKL`` in the FLUX layout (16 latent channels, 8x
  downsampling, no quant convs) trained on sim frames at the model's VAE input size, with L1 + MSE
  reconstruction and a small KL term; then its FLUX-style ``shift_factor`` / ``scaling_factor`` are set from
  the latent statistics so that model latents ``scale * (z - shift)`` have zero mean and unit variance.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import torch

from ..models.vega.configuration_vega import DEFAULT_INSTRUCTION, PROMPT_TEMPLATE
from ..models.vega.image_processing import resize_image
from ..models.vega.tokenization import train_tokenizer

logger = logging.getLogger(__name__)


def instruction_corpus(instructions) -> list[str]:
    """Training texts of the tokenizer: each distinct instruction alone and inside the prompt template."""
    distinct = sorted({t.strip() for t in instructions if t and t.strip()} | {DEFAULT_INSTRUCTION})
    # The stripped template (as the prompts training sees): the corpus of vega-hf 0.1, whose template had no
    # trailing space, so a retrained tokenizer has the same merges.
    return [PROMPT_TEMPLATE.rstrip().format(instruction=t) for t in distinct] + distinct


def train_sim_tokenizer(instructions, vocab_size: int = 1024):
    """A ``PreTrainedTokenizerFast`` trained on :func:`instruction_corpus` (markers at ids 0..6)."""
    corpus = instruction_corpus(instructions)
    if len(corpus) < 2:
        raise ValueError("instructions: expected at least one non-empty instruction")
    return train_tokenizer(corpus, vocab_size=vocab_size)


# ------------------------------------------------------------------------------------------------------ VAE

def sim_vae(block_out_channels=(16, 32, 64, 64), latent_channels: int = 16, sample_size: int = 128):
    """A small FLUX-layout ``AutoencoderKL`` (4 blocks -> 8x downsampling, no quant convs, no mid attention),
    random weights from the global RNG; scale / shift start at 1 / 0 (:func:`train_vae` measures them)."""
    from ..testing_utils import tiny_flux_vae

    return tiny_flux_vae(None, block_out_channels=block_out_channels, latent_channels=latent_channels,
                         norm_num_groups=min(16, min(block_out_channels)), mid_block_add_attention=False,
                         sample_size=sample_size, scaling_factor=1.0, shift_factor=0.0).train()


def frame_pool(rows, max_size: int, stride: int = 16, max_frames: int = 4096, seed: int = 0) -> torch.Tensor:
    """(F, 3, H, W) uint8 frames from ``rows`` (all 12 frames of randomly chosen rows) at the VAE input size."""
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(rows))
    frames = []
    for i in order:
        ex = rows[int(i)]
        for im in list(ex["history_images"]) + list(ex["future_images"]):
            x = resize_image(im, max_size, stride)  # [-1, 1], exactly what the model's VAE input is
            frames.append(((x + 1) * 127.5).round().clamp(0, 255).to(torch.uint8))
        if len(frames) >= max_frames:
            break
    if not frames:
        raise ValueError("rows: no frames to train the VAE on")
    return torch.stack(frames[:max_frames])


def _to_pixels(batch_uint8: torch.Tensor) -> torch.Tensor:
    return batch_uint8.float() / 127.5 - 1.0


def psnr(vae, frames: torch.Tensor, batch_size: int = 32) -> float:
    """Reconstruction PSNR (dB, pixels in [0, 1]) of the posterior mean."""
    err, n = 0.0, 0
    with torch.no_grad():
        for i in range(0, len(frames), batch_size):
            x = _to_pixels(frames[i:i + batch_size])
            rec = vae.decode(vae.encode(x).latent_dist.mode()).sample.clamp(-1, 1)
            err += float(((rec - x) / 2).pow(2).sum())
            n += x.numel()
    return 10 * math.log10(1.0 / max(err / n, 1e-12))


def latent_statistics(vae, frames: torch.Tensor, batch_size: int = 32) -> tuple[float, float]:
    """(shift, scale) with ``scale * (z - shift)`` zero-mean / unit-variance over the posterior means."""
    zs = []
    with torch.no_grad():
        for i in range(0, len(frames), batch_size):
            zs.append(vae.encode(_to_pixels(frames[i:i + batch_size])).latent_dist.mode().flatten())
    z = torch.cat(zs)
    return float(z.mean()), float(1.0 / z.std().clamp_min(1e-6))


def train_vae(frames: torch.Tensor, steps: int, batch_size: int = 16, lr: float = 1e-3, kl_weight: float = 1e-6,
              seed: int = 0, block_out_channels=(16, 32, 64, 64), log_every: int = 50, vae=None):
    """Train :func:`sim_vae` on ``frames`` (uint8, from :func:`frame_pool`); random batches with horizontal flips.

    Loss per pixel: |x - x_hat| + (x - x_hat)^2 on a posterior sample, plus ``kl_weight`` x KL(q || N(0, I))
    per latent element. Returns (vae in eval mode with shift / scale set, history of {step, loss} dicts).
    """
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    vae = vae if vae is not None else sim_vae(block_out_channels, sample_size=int(frames.shape[-1]))
    vae.train()
    opt = torch.optim.AdamW(vae.parameters(), lr=lr, betas=(0.9, 0.99), weight_decay=0.0)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / 50) * 0.5 * (1 + math.cos(math.pi * s / steps)))
    history, start = [], time.perf_counter()
    for step in range(1, steps + 1):
        idx = torch.randint(len(frames), (batch_size,), generator=g)
        x = _to_pixels(frames[idx])
        flip = torch.rand(batch_size, generator=g) < 0.5
        x = torch.where(flip[:, None, None, None], x.flip(-1), x)
        post = vae.encode(x).latent_dist
        rec = vae.decode(post.sample(generator=g)).sample
        kl = post.kl().mean() / post.mean[0].numel()
        loss = (rec - x).abs().mean() + (rec - x).pow(2).mean() + kl_weight * kl
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(vae.parameters(), 1.0)
        opt.step()
        sched.step()
        if step % log_every == 0 or step == steps:
            history.append({"step": step, "loss": float(loss.detach()), "seconds": round(time.perf_counter() - start, 1)})
            logger.info("vae step %d/%d loss %.4f", step, steps, history[-1]["loss"])
    vae.eval()
    shift, scale = latent_statistics(vae, frames[: min(len(frames), 512)])
    vae.register_to_config(shift_factor=shift, scaling_factor=scale)
    return vae, history
