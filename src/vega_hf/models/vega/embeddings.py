"""Embedders of the Vega model (architecture.md §3): timestep MLPs, fixed sin-cos position tables, connector.

Conventions (they decide whether released BAGEL / Vega weights load correctly):
  * timestep embedding: raw t in [0, 1] (t = 1 is noise, no x1000), 256 frequencies
    ``exp(-ln(10000) k / 128)``, output order [cos, sin];
  * 1-D sin-cos: ``omega_k = 1 / 10000^(k / (D/2))``, order [sin, cos];
  * 2-D sin-cos: first half of the channels encodes the column, second half the row, each [sin, cos];
    table row ``row * side + col`` (crop-style: a smaller grid uses the top-left corner, never interpolation).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from transformers.activations import ACT2FN


def timestep_embedding(t: torch.Tensor, dim: int = 256, max_period: float = 10000.0) -> torch.Tensor:
    """(N,) timesteps in [0, 1] -> (N, dim) float32 features [cos(t f_k), sin(t f_k)], f_k = max_period^(-k/half)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def sincos_1d(positions: torch.Tensor, dim: int) -> torch.Tensor:
    """(N,) positions -> (N, dim) float64 [sin(p w_k), cos(p w_k)], w_k = 1 / 10000^(k / (dim/2))."""
    omega = 1.0 / 10000 ** (torch.arange(dim // 2, dtype=torch.float64) / (dim / 2.0))
    out = positions.to(torch.float64)[:, None] * omega[None]
    return torch.cat([torch.sin(out), torch.cos(out)], dim=-1)


def sincos_1d_table(length: int, dim: int) -> torch.Tensor:
    """(length, dim) float32 table of :func:`sincos_1d` for positions 0..length-1."""
    return sincos_1d(torch.arange(length), dim).float()


def sincos_2d_table(side: int, dim: int) -> torch.Tensor:
    """(side * side, dim) float32 table; row ``r * side + c`` = [sincos_1d(c, dim/2), sincos_1d(r, dim/2)]."""
    rows, cols = torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij")
    col_emb = sincos_1d(cols.reshape(-1), dim // 2)
    row_emb = sincos_1d(rows.reshape(-1), dim // 2)
    return torch.cat([col_emb, row_emb], dim=-1).float()


class VegaPositionTable(nn.Module):
    """A fixed sin-cos table looked up by position id. Stored as a persistent buffer ``pos_embed`` so saved
    checkpoints carry it (BAGEL keys ``vit_pos_embed.pos_embed`` / ``latent_pos_embed.pos_embed``)."""

    def __init__(self, kind: str, size: int, dim: int):
        super().__init__()
        if kind not in ("1d", "2d"):
            raise ValueError(f"kind must be '1d' or '2d', got {kind!r}")
        self.kind, self.size, self.dim = kind, size, dim
        self.register_buffer("pos_embed", self.compute_table(), persistent=True)

    def compute_table(self) -> torch.Tensor:
        return sincos_1d_table(self.size, self.dim) if self.kind == "1d" else sincos_2d_table(self.size, self.dim)

    def forward(self, position_ids: torch.Tensor) -> torch.Tensor:
        """(N,) ids -> (N, dim)."""
        return self.pos_embed[position_ids]


class VegaTimestepEmbedder(nn.Module):
    """sinusoidal(t) -> Linear -> SiLU -> Linear (keys ``mlp.0`` / ``mlp.2`` as in BAGEL / DiT)."""

    def __init__(self, hidden_size: int, frequency_size: int = 256):
        super().__init__()
        self.frequency_size = frequency_size
        self.mlp = nn.Sequential(nn.Linear(frequency_size, hidden_size), nn.SiLU(), nn.Linear(hidden_size, hidden_size))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        """(N,) t in [0, 1] -> (N, hidden_size) in the dtype of the MLP."""
        features = timestep_embedding(t, self.frequency_size)
        return self.mlp(features.to(self.mlp[0].weight.dtype))


class VegaConnector(nn.Module):
    """ViT width -> LLM width: Linear, gelu(tanh), Linear (keys ``fc1`` / ``fc2``)."""

    def __init__(self, in_features: int, hidden_size: int, act: str = "gelu_pytorch_tanh"):
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_size)
        self.act = ACT2FN[act]
        self.fc2 = nn.Linear(hidden_size, hidden_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


def encode_vit_patches(vit_model, patches: torch.Tensor, position_ids: torch.Tensor,
                       grids: torch.Tensor) -> torch.Tensor:
    """Run the SigLIP encoder on packed patches with crop-style position ids (BAGEL; no interpolation).

    Args:
        vit_model: a ``transformers.SiglipVisionModel`` (its ``embeddings``, ``encoder``, ``post_layernorm``).
        patches: (N, p * p * 3) pixels in [-1, 1], flattened (row-in-patch, col-in-patch, channel).
        position_ids: (N,) ids ``row * side + col`` into the learned position table.
        grids: (n_images, 2) (rows, cols) of each image, in packing order; sum of rows * cols = N.
    Returns:
        (N, vit hidden) post-layernorm features, in the order of ``patches``.
    """
    emb = vit_model.embeddings
    conv = emb.patch_embedding  # Conv2d weight (D, 3, p, p) -> Linear over (p, p, 3)-flattened patches
    weight = conv.weight.permute(0, 2, 3, 1).reshape(conv.weight.shape[0], -1)
    x = nn.functional.linear(patches.to(weight.dtype), weight, conv.bias) + emb.position_embedding(position_ids)
    sizes = (grids[:, 0] * grids[:, 1]).tolist()
    pieces = list(torch.split(x, sizes))
    out: list[torch.Tensor | None] = [None] * len(pieces)
    # Images of equal size run as one batch; each image attends only to itself.
    by_size: dict[int, list[int]] = {}
    for i, n in enumerate(sizes):
        by_size.setdefault(n, []).append(i)
    for members in by_size.values():
        batch = torch.stack([pieces[i] for i in members])
        hidden = vit_model.post_layernorm(vit_model.encoder(inputs_embeds=batch).last_hidden_state)
        for j, i in enumerate(members):
            out[i] = hidden[j]
    return torch.cat(out) if out else x
