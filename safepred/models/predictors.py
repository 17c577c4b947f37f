"""The predictor family. Every predictor maps a window of images (B, m, 3, S, S) and actions
(B, m, A) to logits of P(safe) at each horizon (B, K), so calibration, conformal bounds,
packaging and the monitor treat them alike. Predictors with an encoder also expose
``forward_latents`` so their sequence parts can train on cached latents.

Every predictor takes ``horizons`` (how many), ``image_size`` and ``action_dim`` first:
the fit fills them in from the data. Each names the LightningModule of its family that
trains it (``task``, a dotted path: ``safepred.tasks``), which declares its stages. A new
variant within a family is one class here and one variant YAML naming it; a predictor of
a new family names its own task (or declares ``stages`` for the generic one)."""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

from safepred.models.encoders import VAE, VQVAE
from safepred.models.evaluators import CNNEvaluator, LatentEvaluator
from safepred.models.forecasters import CodeForecaster, LatentForecaster, SequenceModel
from safepred.models.spec import buildable


def make_encoder(kind: str, image_size: int, latent_dim: int, kl_weight: float = 1.0,
                 augment: float = 0.0, colour: float = 0.0, state_weight: float = 0.0,
                 frames: str = "rgb", geometric: float = 0.0) -> VAE | VQVAE:
    """A VAE (``vae``) or VQ-VAE (``vqvae``) with a flat latent of ``latent_dim``, trained
    with photometric augmentation of strength ``augment``, colour augmentation of
    strength ``colour``, a moved mount of strength ``geometric`` and state supervision of
    weight ``state_weight`` (0: none), reading ``frames`` (a VAE only: ``rgb``,
    ``structure`` or ``levels``; see ``encoders``)."""
    if augment < 0 or colour < 0 or state_weight < 0 or not 0 <= geometric <= 0.5:
        raise ValueError(f"augment, colour and state_weight must be >= 0 and geometric in "
                         f"[0, 0.5], got {augment}, {colour}, {state_weight}, {geometric}")
    if kind == "vae":
        return VAE(image_size, latent_dim, kl_weight=kl_weight, augment=augment, colour=colour,
                   state_weight=state_weight, frames=frames, geometric=geometric)
    if frames != "rgb":
        raise ValueError(f"frames={frames!r} needs the VAE encoder, not {kind!r}")
    if kind == "vqvae":
        tokens = 4
        return VQVAE(image_size, tokens=tokens, code_dim=latent_dim // tokens, augment=augment,
                     colour=colour, state_weight=state_weight, geometric=geometric)
    raise ValueError(f"unknown encoder {kind!r}; use vae or vqvae")


def window_logits(predictor: nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """The whole predictor's logits (B, K): over cached latents when the batch has them
    (each frame encoded once per episode, not once per window it is in), else over images."""
    if "latents" in batch:
        return predictor.forward_latents(batch["latents"], batch["actions"])
    return predictor(batch["images"], batch["actions"])


class SafetyPredictor(nn.Module):
    """Base class: ``forward(images, actions) -> logits (B, K)``; ``task``: the dotted path
    of the LightningModule that trains it (``safepred.tasks``; the generic ``SafetyTask``
    trains a predictor of its own declared ``stages``, else the whole predictor on its
    windows); ``out_steps`` latents per horizon reach the evaluator; ``encoder`` is the
    per-frame encoder (None for a predictor without one)."""

    task: str = "safepred.tasks.SafetyTask"
    out_steps: int = 1
    #: appearances the invariance stage draws the training frames under (0: no stage)
    views: int = 0
    views_per_frame: int = 2

    def __init__(self, horizons: int, image_size: int = 64, action_dim: int = 2) -> None:
        super().__init__()
        self.horizons, self.image_size, self.action_dim = horizons, image_size, action_dim
        #: the per-frame encoder (a submodule once a subclass sets one)
        self.encoder: nn.Module | None = None

    def _set_views(self, views: int, views_per_frame: int) -> None:
        """The invariance stage's setting (``tasks.stages.INVARIANCE``): draw the training
        frames under ``views`` appearances, ``views_per_frame`` each (0 views: no stage)."""
        if views < 0 or not 1 <= views_per_frame or (views and views_per_frame > views):
            raise ValueError(f"views must be >= 0 and views_per_frame in [1, views], got "
                             f"{views}, {views_per_frame}")
        if views and not isinstance(self.encoder, VAE):
            raise ValueError(f"views (the invariance stage) needs the VAE encoder, not "
                             f"{type(self.encoder).__name__}")
        self.views, self.views_per_frame = int(views), int(views_per_frame)

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """Per-frame latents (B, m, D) of a window of images."""
        b, m = images.shape[:2]
        return self.encoder.encode(images.flatten(0, 1)).view(b, m, -1)

    def forward_latents(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, images: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.forward_latents(self.encode(images), actions)

    @torch.no_grad()
    def predict_proba(self, images: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Raw (uncalibrated) P(safe) at each horizon, (B, K)."""
        return torch.sigmoid(self(images, actions))


@buildable
class MonolithicCNN(SafetyPredictor):
    """CNN on the window's current image (+ its action): E and V in one network."""

    task = "safepred.tasks.MonolithicTask"

    def __init__(self, horizons: int, image_size: int = 64, action_dim: int = 2,
                 use_action: bool = True, hidden: int = 128) -> None:
        super().__init__(horizons, image_size, action_dim)
        self.use_action = use_action
        self.cnn = CNNEvaluator(image_size, action_dim if use_action else 0, horizons, hidden)

    def forward(self, images: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.cnn(images[:, -1], actions[:, -1] if self.use_action else None)


@buildable
class MonolithicSequence(SafetyPredictor):
    """Encoder latents of the window (+ actions) -> LSTM/BiLSTM/Transformer -> logits."""

    task = "safepred.tasks.MonolithicTask"

    def __init__(self, horizons: int, image_size: int = 64, action_dim: int = 2,
                 kind: Literal["lstm", "bilstm", "transformer"] = "lstm",
                 encoder: Literal["vae", "vqvae"] = "vae", latent_dim: int = 32,
                 hidden: int = 64, kl_weight: float = 1.0, augment: float = 0.0,
                 colour: float = 0.0, state_weight: float = 0.0,
                 frames: Literal["rgb", "structure", "levels"] = "rgb", views: int = 0,
                 views_per_frame: int = 2, geometric: float = 0.0) -> None:
        super().__init__(horizons, image_size, action_dim)
        self.kind = kind
        self.encoder = encoder = make_encoder(encoder, image_size, latent_dim, kl_weight,
                                              augment, colour, state_weight, frames,
                                              geometric)
        self._set_views(views, views_per_frame)
        self.seq = SequenceModel(kind, encoder.latent_dim + action_dim, hidden)
        self.head = nn.Linear(self.seq.out_features, horizons)

    def forward_latents(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.head(self.seq(torch.cat([latents, actions], -1)))


@buildable
class CompositeLatentPredictor(SafetyPredictor):
    """E -> latent forecaster P_l -> latent evaluator V over the n forecast latents.

    With ``forecaster="vq_transformer"`` the encoder is a VQ-VAE and the forecaster
    predicts the future frames' discrete codes; their codebook vectors go to the evaluator.
    """

    task = "safepred.tasks.CompositeLatentTask"

    def __init__(self, horizons: int, image_size: int = 64, action_dim: int = 2,
                 forecaster: Literal["lstm", "bilstm", "transformer", "vq_transformer"] = "lstm",
                 encoder: Literal["vae", "vqvae"] = "vae", latent_dim: int = 32,
                 out_steps: int = 1, hidden: int = 128, evaluator_hidden: int = 32,
                 kl_weight: float = 1.0, augment: float = 0.0, colour: float = 0.0,
                 state_weight: float = 0.0,
                 frames: Literal["rgb", "structure", "levels"] = "rgb", views: int = 0,
                 views_per_frame: int = 2, geometric: float = 0.0) -> None:
        super().__init__(horizons, image_size, action_dim)
        if forecaster == "vq_transformer":
            encoder = "vqvae"
        encoder = make_encoder(encoder, image_size, latent_dim, kl_weight, augment, colour,
                               state_weight, frames, geometric)
        self.encoder, self.out_steps, self.kind = encoder, out_steps, forecaster
        self._set_views(views, views_per_frame)
        d = encoder.latent_dim
        if forecaster == "vq_transformer":
            self.forecaster = CodeForecaster(d, action_dim, horizons, encoder.tokens,
                                             encoder.codebook_size, out_steps, hidden)
        else:
            self.forecaster = LatentForecaster(forecaster, d, action_dim, horizons, out_steps,
                                               hidden)
        self.evaluator = LatentEvaluator(d, evaluator_hidden)

    def forecast(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Forecast latents (B, K, n, D)."""
        out = self.forecaster(latents, actions)
        if self.kind == "vq_transformer":
            return self.encoder.embed(out.argmax(-1))
        return out

    def forward_latents(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        f = self.forecast(latents, actions)
        b, k, n, d = f.shape
        return self.evaluator(f.reshape(b * k, n, d)).view(b, k)


@buildable
class CompositeImagePredictor(SafetyPredictor):
    """Image forecaster P_g (E -> latent forecaster -> VAE decoder) -> CNN image evaluator V
    trained on real labelled frames. The decoded frames are what MEMO adapts to."""

    task = "safepred.tasks.CompositeImageTask"

    def __init__(self, horizons: int, image_size: int = 64, action_dim: int = 2,
                 forecaster: Literal["lstm", "bilstm", "transformer"] = "lstm",
                 latent_dim: int = 32, hidden: int = 128, evaluator_hidden: int = 128,
                 kl_weight: float = 1.0, augment: float = 0.0, colour: float = 0.0,
                 state_weight: float = 0.0, geometric: float = 0.0) -> None:
        super().__init__(horizons, image_size, action_dim)
        encoder = make_encoder("vae", image_size, latent_dim, kl_weight, augment, colour,
                               state_weight, geometric=geometric)
        self.encoder, self.out_steps, self.kind = encoder, 1, forecaster
        self.forecaster = LatentForecaster(forecaster, encoder.latent_dim, action_dim, horizons,
                                           1, hidden)
        self.evaluator = CNNEvaluator(encoder.image_size, 0, 1, evaluator_hidden)

    def forecast_images(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Forecast frames (B, K, 3, S, S) at each horizon."""
        f = self.forecaster(latents, actions)[:, :, -1]  # (B, K, D)
        b, k, d = f.shape
        return self.encoder.decode(f.reshape(b * k, d)).view(b, k, 3, *self.encoder_hw())

    def encoder_hw(self) -> tuple[int, int]:
        s = self.encoder.image_size
        return s, s

    def forward_latents(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        imgs = self.forecast_images(latents, actions)
        b, k = imgs.shape[:2]
        return self.evaluator(imgs.flatten(0, 1)).view(b, k)
