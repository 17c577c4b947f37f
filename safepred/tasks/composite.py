"""The composite families' LightningModules: a forecaster between the encoder and the
evaluator. ``CompositeLatentTask`` trains the encoder, then the latent forecaster on the
cached latents (MSE on the true future latents, or cross-entropy on the future codes),
then the latent evaluator on the true latents of labelled steps; ``CompositeImageTask``
the encoder, the forecaster, then the CNN image evaluator on real labelled frames. Each
predictor of the family may add the invariance stage last (``views``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from safepred.tasks.base import SafetyTask
from safepred.tasks.stages import (
    ENCODER,
    Batch,
    Stage,
    label_loss,
    weighted_mean,
    with_invariance,
)


def forecast(predictor: nn.Module, batch: Batch) -> tuple[torch.Tensor, None]:
    """MSE on the true future latents, or cross-entropy on the future codes; forecast
    steps past the episode's end weigh nothing."""
    out = predictor.forecaster(batch["latents"], batch["actions"])
    fm = batch.get("future_mask", torch.ones(out.shape[:2], device=out.device))
    if "future_codes" in batch and out.dim() == 5:
        ce = F.cross_entropy(out.movedim(-1, 1), batch["future_codes"], reduction="none")
        return weighted_mean(ce, fm), None
    return weighted_mean((out - batch["future"]).pow(2), fm), None


def frame_labels(predictor: nn.Module, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """An image evaluator on real labelled frames."""
    logits = predictor.evaluator(batch["images"][:, -1])
    return label_loss(logits, batch), logits


def latent_labels(predictor: nn.Module, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """A latent evaluator on the true latents of the steps ending at the labelled step."""
    logits = predictor.evaluator(batch["latents"])[:, None]
    return label_loss(logits, batch), logits


FORECASTER = Stage("forecaster", "forecaster", "latents", forecast, after=("encoder",),
                   hparams=("out_steps",))
IMAGE_EVALUATOR = Stage("evaluator", "evaluator", "images", frame_labels, samples="steps",
                        hparams=("out_steps",))
LATENT_EVALUATOR = Stage("evaluator", "evaluator", "latents", latent_labels, samples="steps",
                         after=("encoder",), hparams=("out_steps",))


class CompositeLatentTask(SafetyTask):
    """Trains ``CompositeLatentPredictor``: encoder, latent forecaster, latent evaluator
    (then the invariance stage where the predictor has ``views``)."""

    def stages_of(self, predictor: nn.Module) -> tuple[Stage, ...]:
        return with_invariance((ENCODER, FORECASTER, LATENT_EVALUATOR), predictor.views)


class CompositeImageTask(SafetyTask):
    """Trains ``CompositeImagePredictor``: encoder, latent forecaster (whose forecasts the
    VAE decodes into frames), CNN image evaluator on real labelled frames."""

    def stages_of(self, predictor: nn.Module) -> tuple[Stage, ...]:
        return (ENCODER, FORECASTER, IMAGE_EVALUATOR)
