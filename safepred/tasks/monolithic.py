"""Monolithic predictors: a CNN on the current image, or a sequence model over latents."""

from __future__ import annotations

from typing import Literal

from safepred.models.encoders import VAE, VQVAE
from safepred.models.predictors import MonolithicCNN, MonolithicSequence
from safepred.tasks.base import SafetyTask


def make_encoder(kind: str, image_size: int, latent_dim: int, kl_weight: float = 1.0):
    """A VAE (``vae``) or VQ-VAE (``vqvae``) with a flat latent of ``latent_dim``."""
    if kind == "vae":
        return VAE(image_size, latent_dim, kl_weight=kl_weight)
    if kind == "vqvae":
        tokens = 4
        return VQVAE(image_size, tokens=tokens, code_dim=latent_dim // tokens)
    raise ValueError(f"unknown encoder {kind!r}; use vae or vqvae")


class MonolithicCNNTask(SafetyTask):
    """CNN on the window's current image (+ action) -> P(safe) at each horizon."""

    def __init__(self, horizons: list[int], image_size: int = 64, action_dim: int = 2,
                 use_action: bool = True, hidden: int = 128, lr: float = 1e-3,
                 lr_factor: float = 0.1, lr_patience: int = 5, threshold: float = 0.5) -> None:
        super().__init__(horizons, lr, lr_factor, lr_patience, threshold)
        self.save_hyperparameters()
        self.predictor = MonolithicCNN(len(horizons), image_size, action_dim, use_action, hidden)


class MonolithicSequenceTask(SafetyTask):
    """Encoder latents of the window (+ actions) -> LSTM / BiLSTM / Transformer -> P(safe)."""

    def __init__(self, horizons: list[int], kind: Literal["lstm", "bilstm", "transformer"] = "lstm",
                 encoder: Literal["vae", "vqvae"] = "vae", latent_dim: int = 32,
                 image_size: int = 64, action_dim: int = 2, hidden: int = 64,
                 kl_weight: float = 1.0, lr: float = 1e-3, lr_factor: float = 0.1,
                 lr_patience: int = 5, threshold: float = 0.5) -> None:
        super().__init__(horizons, lr, lr_factor, lr_patience, threshold)
        self.save_hyperparameters()
        enc = make_encoder(encoder, image_size, latent_dim, kl_weight)
        self.predictor = MonolithicSequence(len(horizons), enc, action_dim, kind, hidden)
