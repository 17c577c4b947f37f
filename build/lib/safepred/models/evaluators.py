"""Safety evaluators V: a CNN on an image (+ action) and a small LSTM over latents."""

from __future__ import annotations

import torch
from torch import nn


class CNNEvaluator(nn.Module):
    """The paper's CNN: two conv layers (kernels 3 and 5) with max-pooling, three linear
    layers. (B, 3, S, S) [+ (B, A) actions] -> logits (B, outputs) of P(safe)."""

    def __init__(self, image_size: int = 64, action_dim: int = 0, outputs: int = 1,
                 hidden: int = 128) -> None:
        super().__init__()
        self.action_dim, self.outputs = action_dim, outputs
        self.features = nn.Sequential(
            nn.Conv2d(3, 16, 3, padding=1), nn.BatchNorm2d(16), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(16, 32, 5, padding=2), nn.BatchNorm2d(32), nn.ReLU(), nn.MaxPool2d(2),
            nn.AdaptiveAvgPool2d(8), nn.Flatten(),
        )
        self.head = nn.Sequential(
            nn.Linear(32 * 64 + action_dim, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden // 2), nn.ReLU(),
            nn.Linear(hidden // 2, outputs),
        )

    def forward(self, images: torch.Tensor, actions: torch.Tensor | None = None) -> torch.Tensor:
        h = self.features(images)
        if self.action_dim:
            h = torch.cat([h, actions], -1)
        return self.head(h)


class LatentEvaluator(nn.Module):
    """A lightweight unidirectional LSTM over a latent sequence (B, n, D) -> logit (B,)."""

    def __init__(self, latent_dim: int = 32, hidden: int = 32) -> None:
        super().__init__()
        self.rnn = nn.LSTM(latent_dim, hidden, batch_first=True)
        self.head = nn.Linear(hidden, 1)

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        out, _ = self.rnn(latents)
        return self.head(out[:, -1]).squeeze(-1)
