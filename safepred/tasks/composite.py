"""Composite predictors: encoder -> forecaster -> evaluator, trained stage by stage."""

from __future__ import annotations

from typing import Literal

from safepred.models.predictors import CompositeImagePredictor, CompositeLatentPredictor
from safepred.tasks.base import SafetyTask
from safepred.tasks.monolithic import make_encoder


class CompositeLatentTask(SafetyTask):
    """E (VAE | VQ-VAE) -> latent forecaster (LSTM | BiLSTM | Transformer | VQ-Transformer)
    -> latent LSTM evaluator over the ``out_steps`` forecast latents ending at i+k."""

    def __init__(self, horizons: list[int],
                 forecaster: Literal["lstm", "bilstm", "transformer", "vq_transformer"] = "lstm",
                 encoder: Literal["vae", "vqvae"] = "vae", latent_dim: int = 32,
                 image_size: int = 64, action_dim: int = 2, out_steps: int = 1,
                 hidden: int = 128, evaluator_hidden: int = 32, kl_weight: float = 1.0,
                 lr: float = 1e-3, lr_factor: float = 0.1, lr_patience: int = 5,
                 threshold: float = 0.5) -> None:
        super().__init__(horizons, lr, lr_factor, lr_patience, threshold)
        self.save_hyperparameters()
        if forecaster == "vq_transformer":
            encoder = "vqvae"
        enc = make_encoder(encoder, image_size, latent_dim, kl_weight)
        self.predictor = CompositeLatentPredictor(len(horizons), enc, action_dim, forecaster,
                                                  out_steps, hidden, evaluator_hidden)


class CompositeImageTask(SafetyTask):
    """Image forecaster (VAE encoder -> latent forecaster -> VAE decoder) -> CNN evaluator
    trained on real labelled frames."""

    def __init__(self, horizons: list[int],
                 forecaster: Literal["lstm", "bilstm", "transformer"] = "lstm",
                 latent_dim: int = 32, image_size: int = 64, action_dim: int = 2,
                 hidden: int = 128, evaluator_hidden: int = 128, kl_weight: float = 1.0,
                 lr: float = 1e-3, lr_factor: float = 0.1, lr_patience: int = 5,
                 threshold: float = 0.5) -> None:
        super().__init__(horizons, lr, lr_factor, lr_patience, threshold)
        self.save_hyperparameters()
        enc = make_encoder("vae", image_size, latent_dim, kl_weight)
        self.predictor = CompositeImagePredictor(len(horizons), enc, action_dim, forecaster,
                                                 hidden, evaluator_hidden)
