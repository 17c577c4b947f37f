"""Image encoders E: a VAE (continuous latents) and a VQ-VAE (discrete codes)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from safepred.models.spec import buildable


def _conv_stack(channels: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    c_in = 3
    for c in channels:
        layers += [nn.Conv2d(c_in, c, 4, stride=2, padding=1), nn.BatchNorm2d(c), nn.ReLU()]
        c_in = c
    return nn.Sequential(*layers)


def _deconv_stack(channels: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    rev = list(reversed(channels))
    for c_in, c_out in zip(rev[:-1], rev[1:], strict=True):
        layers += [nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1), nn.BatchNorm2d(c_out),
                   nn.ReLU()]
    layers += [nn.ConvTranspose2d(rev[-1], 3, 4, stride=2, padding=1), nn.Sigmoid()]
    return nn.Sequential(*layers)


@buildable
class VAE(nn.Module):
    """4 conv layers + 2 linear (mean, log-variance) to a latent of ``latent_dim``; the decoder
    mirrors it with transposed convolutions. Images are (B, 3, S, S) in [0, 1].

    Loss: reconstruction MSE (summed over pixels, the paper's lambda2 = pixel count) +
    ``kl_weight`` * KL (lambda1).
    """

    def __init__(self, image_size: int = 64, latent_dim: int = 32,
                 channels: tuple[int, ...] = (32, 64, 128, 256), kl_weight: float = 1.0) -> None:
        super().__init__()
        if image_size % 16:
            raise ValueError(f"VAE image_size must be a multiple of 16, got {image_size}")
        self.image_size, self.latent_dim, self.kl_weight = image_size, latent_dim, kl_weight
        self.channels = tuple(channels)
        self.grid = image_size // 16
        flat = channels[-1] * self.grid**2
        self.enc = _conv_stack(self.channels)
        self.mu = nn.Linear(flat, latent_dim)
        self.logvar = nn.Linear(flat, latent_dim)
        self.fc_dec = nn.Linear(latent_dim, flat)
        self.dec = _deconv_stack(self.channels)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Deterministic latent (the posterior mean) of images (B, 3, S, S)."""
        return self.mu(self.enc(x).flatten(1))

    def encode_with_codes(self, x: torch.Tensor) -> tuple[torch.Tensor, None]:
        """Latents of images and their discrete codes (a VAE has none): what the latent
        cache stores for the stages that read latents."""
        return self.encode(x), None

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        h = self.fc_dec(z).view(-1, self.channels[-1], self.grid, self.grid)
        return self.dec(h)

    def forward(self, x: torch.Tensor):
        h = self.enc(x).flatten(1)
        mu, logvar = self.mu(h), self.logvar(h).clamp(-10, 10)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp() if self.training else mu
        return self.decode(z), mu, logvar

    def loss(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        recon, mu, logvar = self(x)
        rec = F.mse_loss(recon, x, reduction="sum") / len(x)
        kl = -0.5 * torch.sum(1 + logvar - mu.pow(2) - logvar.exp()) / len(x)
        return {"loss": rec + self.kl_weight * kl, "recon": rec, "kl": kl}


@buildable
class VQVAE(nn.Module):
    """A VQ-VAE whose latent is ``tokens`` code vectors from a codebook of ``codebook_size``.

    The flat latent (tokens * code_dim values, 32 by default) is the concatenation of the
    chosen codebook vectors; ``codes`` gives the discrete indices the VQ-Transformer
    forecasts. Straight-through gradients; loss = reconstruction + codebook + beta * commitment.
    """

    def __init__(self, image_size: int = 64, tokens: int = 4, code_dim: int = 8,
                 codebook_size: int = 64, channels: tuple[int, ...] = (32, 64, 128, 256),
                 beta: float = 0.25) -> None:
        super().__init__()
        if image_size % 16:
            raise ValueError(f"VQVAE image_size must be a multiple of 16, got {image_size}")
        self.image_size, self.tokens, self.code_dim = image_size, tokens, code_dim
        self.codebook_size, self.beta, self.channels = codebook_size, beta, tuple(channels)
        self.latent_dim = tokens * code_dim
        self.grid = image_size // 16
        flat = channels[-1] * self.grid**2
        self.enc = _conv_stack(self.channels)
        self.pre = nn.Linear(flat, self.latent_dim)
        self.codebook = nn.Embedding(codebook_size, code_dim)
        self.codebook.weight.data.uniform_(-1 / codebook_size, 1 / codebook_size)
        self.fc_dec = nn.Linear(self.latent_dim, flat)
        self.dec = _deconv_stack(self.channels)

    def _pre(self, x: torch.Tensor) -> torch.Tensor:
        return self.pre(self.enc(x).flatten(1)).view(-1, self.tokens, self.code_dim)

    def quantize(self, ze: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest codebook entries of (B, tokens, code_dim) vectors: (codes, vectors)."""
        d = (ze.unsqueeze(-2) - self.codebook.weight).pow(2).sum(-1)
        codes = d.argmin(-1)
        return codes, self.codebook(codes)

    def codes(self, x: torch.Tensor) -> torch.Tensor:
        """Discrete codes (B, tokens) of images."""
        return self.quantize(self._pre(x))[0]

    def embed(self, codes: torch.Tensor) -> torch.Tensor:
        """Flat latents (..., latent_dim) of codes (..., tokens)."""
        return self.codebook(codes).flatten(-2)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.embed(self.codes(x))

    def encode_with_codes(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Latents of images and their discrete codes (what the VQ-Transformer forecasts)."""
        codes = self.codes(x)
        return self.embed(codes), codes

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        h = self.fc_dec(z).view(-1, self.channels[-1], self.grid, self.grid)
        return self.dec(h)

    def loss(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        ze = self._pre(x)
        _, zq = self.quantize(ze)
        codebook = F.mse_loss(zq, ze.detach())
        commit = F.mse_loss(ze, zq.detach())
        zq_st = ze + (zq - ze).detach()  # straight-through estimator
        recon = self.decode(zq_st.flatten(1))
        rec = F.mse_loss(recon, x, reduction="sum") / len(x)
        return {"loss": rec + codebook + self.beta * commit, "recon": rec, "commit": commit}
