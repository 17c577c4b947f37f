"""Sequence operators and latent forecasters P_l (LSTM, BiLSTM, Transformer, VQ-Transformer)."""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

SequenceKind = Literal["lstm", "bilstm", "transformer"]


class SequenceModel(nn.Module):
    """(B, m, in_dim) -> (B, out_features): the representation of the window's last step.

    ``lstm``: one unidirectional layer; ``bilstm``: both directions, concatenated;
    ``transformer``: self-attention over the window with learned positions.
    """

    def __init__(self, kind: SequenceKind, in_dim: int, hidden: int = 64, layers: int = 1,
                 heads: int = 4, max_len: int = 64) -> None:
        super().__init__()
        self.kind = kind
        if kind in ("lstm", "bilstm"):
            self.rnn = nn.LSTM(in_dim, hidden, layers, batch_first=True,
                               bidirectional=kind == "bilstm")
            self.out_features = hidden * (2 if kind == "bilstm" else 1)
        elif kind == "transformer":
            self.proj = nn.Linear(in_dim, hidden)
            self.pos = nn.Parameter(torch.zeros(1, max_len, hidden))
            layer = nn.TransformerEncoderLayer(hidden, heads, 2 * hidden, dropout=0.0,
                                               batch_first=True)
            self.attn = nn.TransformerEncoder(layer, layers)
            self.out_features = hidden
        else:
            raise ValueError(f"unknown sequence model {kind!r}; use lstm, bilstm or transformer")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.kind == "transformer":
            h = self.attn(self.proj(x) + self.pos[:, : x.shape[1]])
            return h[:, -1]
        out, _ = self.rnn(x)
        return out[:, -1]


class LatentForecaster(nn.Module):
    """Window of latents (+ actions) -> for each horizon k the n latents ending at i+k.

    Output (B, K, n, D) is a residual on the window's last latent, which is the natural
    prior for short horizons.
    """

    def __init__(self, kind: SequenceKind, latent_dim: int, action_dim: int, horizons: int,
                 out_steps: int = 1, hidden: int = 128, layers: int = 1) -> None:
        super().__init__()
        self.latent_dim, self.horizons, self.out_steps = latent_dim, horizons, out_steps
        self.seq = SequenceModel(kind, latent_dim + action_dim, hidden, layers)
        self.head = nn.Linear(self.seq.out_features, horizons * out_steps * latent_dim)

    def forward(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        h = self.seq(torch.cat([latents, actions], -1))
        delta = self.head(h).view(-1, self.horizons, self.out_steps, self.latent_dim)
        return latents[:, -1, None, None, :] + delta


class CodeForecaster(nn.Module):
    """VQ-Transformer: window of VQ code embeddings -> logits over the codebook for every
    token of the n future frames at each horizon: (B, K, n, tokens, codebook_size)."""

    def __init__(self, latent_dim: int, action_dim: int, horizons: int, tokens: int,
                 codebook_size: int, out_steps: int = 1, hidden: int = 128,
                 layers: int = 2) -> None:
        super().__init__()
        self.horizons, self.out_steps = horizons, out_steps
        self.tokens, self.codebook_size = tokens, codebook_size
        self.seq = SequenceModel("transformer", latent_dim + action_dim, hidden, layers)
        self.head = nn.Linear(hidden, horizons * out_steps * tokens * codebook_size)

    def forward(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        h = self.seq(torch.cat([latents, actions], -1))
        return self.head(h).view(-1, self.horizons, self.out_steps, self.tokens,
                                 self.codebook_size)
