"""How the history frames go through the VAE encoder: in pairs (:func:`encode_in_pairs`), and one frame alone with
the bits it gets in a pair.

Single frames. PyTorch's CPU kernels look at a tensor's strides, and a batch of one frame is laid out
differently from one frame of a batch: in the FLUX VAE's mid-block attention the output of a (1, C, H, W) call
is channels-last with stride[0] = C (the batch stride of a size-1 dimension is free), in a batched call it is
C * H * W, and the ResNet block after it then takes another kernel path (measured on torch 2.13: latents differ
by ~5e-6). :func:`batched_layout` restrides every 4-D output of the encoder's modules in a 1-frame call to the
layout a batched call gives each frame (same memory, only the size-1 stride changes), so a frame encoded alone
gets the bits it gets in a batch -- where the convolution backend itself does not depend on the batch size.
It does for small images (batch 1 with under 20,480 input values per 3x3 convolution runs the native kernel,
batch >= 2 oneDNN), so the frame cache checks once per VAE and size that the single path matches the batched
one (:class:`SingleFramePolicy`) and otherwise pads a lone frame to a batch of two.

Measured and not kept (benchmarks/bench_encoders.py, README "Speed"; FLUX-layout encoder at 256x144, one
thread, AMD EPYC with AVX2 and no bf16 instructions): channels-last weights and input, oneDNN-prepacked weights
(``torch.utils.mkldnn``), ``torch.compile`` (two minutes to compile) -- none faster beyond the noise of a
shared machine, and each moves the latents' last bits; bf16 autocast -- emulated here, over 20x slower. Batching
frames of several scenes into one big batch would give them other bits (16 frames and up), and per frame it
costs what a lone frame costs on one thread: every call encodes in pairs (:func:`encode_in_pairs`).
"""

from __future__ import annotations

import contextlib

import torch

from ...models.vega.image_processing import vae_encode


def _restride(module, args, output):
    # Forward hook: a (1, C, H, W) output whose batch stride is not C * H * W gets the batched stride.
    if isinstance(output, torch.Tensor) and output.dim() == 4 and output.shape[0] == 1:
        c, h, w = output.shape[1:]
        if output.stride(0) != c * h * w:
            return output.as_strided(output.shape, (c * h * w, *output.stride()[1:]))
    return output


@contextlib.contextmanager
def batched_layout(encoder: torch.nn.Module):
    """Within the block, every module of ``encoder`` hands on 1-frame outputs in the batched layout (above)."""
    handles = [m.register_forward_hook(_restride) for m in encoder.modules()]
    try:
        yield
    finally:
        for h in handles:
            h.remove()


def encode_frames(vae, pixels: torch.Tensor, sample: bool = False, generator=None,
                  single: bool = False) -> torch.Tensor:
    """(M, 3, H, W) pixels in [-1, 1] -> (M, C, H/8, W/8) model latents: exactly
    :func:`~vega_hf.models.vega.image_processing.vae_encode`, with ``single=True`` (M = 1) in the batched layout
    (:func:`batched_layout`)."""
    with batched_layout(vae.encoder) if single else contextlib.nullcontext():
        return vae_encode(vae, pixels, sample, generator)


def encode_padded(vae, pixels: torch.Tensor) -> torch.Tensor:
    """(1, 3, H, W) -> (1, C, h, w) latents: the frame twice in a pair, its first latent (a pair's bits)."""
    return encode_frames(vae, pixels.repeat(2, 1, 1, 1))[:1]


def encode_in_pairs(vae, pixels: torch.Tensor, single: SingleFramePolicy | None = None,
                    context: tuple = ()) -> torch.Tensor:
    """(M, 3, H, W) pixels in [-1, 1] -> (M, C, H/8, W/8) model latents (posterior mean), every frame encoded in
    a VAE batch of exactly two frames: a frame's bits then depend neither on how many frames a call has nor on
    which of them a frame cache already held. (Batches of 2, 4 and 8 give a frame the same bits on CPU, but a
    batch of 16 or more other ones: oneDNN blocks a large batch differently, ~1e-6 on the embedded VAE.) An odd
    last frame goes through ``single`` (alone where that is exact, :class:`SingleFramePolicy`), else it is
    encoded twice in a pair. Costs what one big batch costs on one thread (per frame, measured); on a GPU the
    batch of two leaves throughput unused, a price of exactness (a 7B plan's time is its transformer's)."""
    m = pixels.shape[0]
    even = m - m % 2
    parts = [encode_frames(vae, pixels[i:i + 2]) for i in range(0, even, 2)]
    if m % 2:
        last = pixels[even:]
        parts.append(single.encode_one(vae, last, context) if single is not None else encode_padded(vae, last))
    return torch.cat(parts)


class SingleFramePolicy:
    """Whether a lone frame may be encoded alone (in the batched layout) with the bits of a batched call.

    Kernel choice depends on shapes and strides, not on values, so one check per feature context (VAE, sizes)
    decides: the first lone frame is encoded both ways (padded to two, and alone); the padded result is
    used, and later lone frames take the single path only if the two agreed bit for bit.
    """

    def __init__(self):
        self._exact: dict = {}

    def encode_one(self, vae, pixels: torch.Tensor, context: tuple) -> torch.Tensor:
        """(1, 3, H, W) -> (1, C, h, w) latents (posterior mean) with the bits of a batched encode."""
        verdict = self._exact.get(context)
        if verdict:
            return encode_frames(vae, pixels, single=True)
        padded = encode_padded(vae, pixels)
        if verdict is None:
            self._exact[context] = torch.equal(encode_frames(vae, pixels, single=True), padded)
        return padded

