"""The training stages, declared as data, and the steps every family shares.

A family's task (``tasks.monolithic``, ``tasks.composite``) lists its predictors' stages
in training order. Each names the part it trains, what its samples read (raw images, or
the latents a trained encoder gives), which earlier stages its data depend on, its loss,
and the task hyperparameters that change how it trains. ``safepred.staging`` trains them
in order; nothing else needs to know a stage by name. Here: the encoder's stage, the
invariance to appearance, and a whole predictor trained on its windows' labels.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from safepred.models.encoders import batch_statistics
from safepred.models.predictors import window_logits

Batch = dict[str, torch.Tensor]
#: a stage's loss: (predictor, batch) -> (loss, logits of P(safe) or None)
Loss = Callable[[nn.Module, Batch], tuple[torch.Tensor, torch.Tensor | None]]


def weighted_mean(values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` weighed by ``weights`` (B, K), broadcast over trailing dims."""
    w = weights.view(*weights.shape, *[1] * (values.dim() - weights.dim())).expand_as(values)
    return (values * w).sum() / w.sum().clamp_min(1e-8)


def label_loss(logits: torch.Tensor, batch: Batch) -> torch.Tensor:
    """Cross-entropy (BCE on logits) over the known labels only, weighed per horizon and
    class when the batch carries weights (masked labels weigh nothing)."""
    y = batch["labels"]
    w = batch.get("weight", batch.get("mask", torch.ones_like(y)))
    return weighted_mean(F.binary_cross_entropy_with_logits(logits, y, reduction="none"), w)


def reconstruction(predictor: nn.Module, batch: Batch) -> tuple[torch.Tensor, None]:
    """The encoder's own loss (VAE / VQ-VAE) on the window's current frame (and its true
    state, which the encoder's state supervision reads)."""
    return predictor.encoder.loss(batch["images"][:, -1], batch.get("state"))["loss"], None


def appearance_invariance(predictor: nn.Module, batch: Batch) -> tuple[torch.Tensor, None]:
    """The encoder's latent of a recorded moment drawn under another appearance, and of
    the recorded frame itself, against the recorded frame's latent as the trained encoder
    gave it (squared error summed over the latent, mean over the batch): a new palette
    must read as the familiar look does, and the familiar look must not move.

    A batch holds views of one appearance (``data.views.AppearanceBatches``), and the
    views and the recorded frames are each standardised by their own statistics: what a
    monitor adapting its normalisation to a stream under one palette does. The running
    statistics do not move (``staging.clean_statistics`` estimates them anew after the
    stage)."""
    encoder, target = predictor.encoder, batch["target"]
    with batch_statistics(encoder):
        views = (encoder.encode(batch["views"]) - target).pow(2).sum(1).mean()
        frames = (encoder.encode(batch["images"]) - target).pow(2).sum(1).mean()
    return views + frames, None


def window_labels(predictor: nn.Module, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """The predictor's logits at every horizon against the window's labels."""
    logits = window_logits(predictor, batch)
    return label_loss(logits, batch), logits


@dataclass(frozen=True)
class Stage:
    """One training stage.

    Args:
        name: metric prefix and checkpoint name (``encoder/val_loss``).
        module: the predictor's attribute it trains; None: everything but the encoder.
        reads: ``images`` or ``latents`` (the cached latents of the trained encoder).
        samples: ``windows`` (a window and its labels at every horizon), ``steps``
            (the labelled steps one evaluator scores, each with the frames ending there)
            or ``views`` (recorded frames drawn under other appearances, ``data.views``).
        after: the stages whose trained weights its samples depend on.
        loss: ``(predictor, batch) -> (loss, logits or None)``.
        hparams: task hyperparameters that change how it trains (cache key).
        frozen_encoder: keep the encoder in eval mode while this stage trains.
        lr_scale: the stage's learning rate as a share of the task's.
    """

    name: str
    module: str | None
    reads: Literal["images", "latents"]
    loss: Loss
    samples: Literal["windows", "steps", "views"] = "windows"
    after: tuple[str, ...] = ()
    hparams: tuple[str, ...] = ()
    frozen_encoder: bool = True
    lr_scale: float = 1.0

    def trained(self, predictor: nn.Module) -> nn.Module:
        """The part of ``predictor`` this stage trains."""
        return predictor if self.module is None else getattr(predictor, self.module)

    def parameters(self, predictor: nn.Module) -> list[nn.Parameter]:
        """The parameters this stage optimises (a trained encoder stays frozen)."""
        if self.module is not None:
            return list(getattr(predictor, self.module).parameters())
        encoder = predictor.encoder
        frozen = {id(q) for q in encoder.parameters()} if encoder is not None else set()
        return [q for q in predictor.parameters() if id(q) not in frozen]


ENCODER = Stage("encoder", "encoder", "images", reconstruction,
                hparams=("kl_weight", "augment", "colour", "state_weight", "frames",
                         "geometric"),
                frozen_encoder=False)
#: last, after every stage that reads latents: the invariance to appearance (a
#: predictor's ``views`` > 0). The encoder moves from its trained weights at 0.3 of the
#: task's rate; its running batch-norm statistics (what ``predict`` reads and
#: ``monitor.adapt`` starts from) are estimated anew from the recorded train frames after
#: it (``staging.clean_statistics``)
INVARIANCE = Stage("invariance", "encoder", "images", appearance_invariance, samples="views",
                   after=("encoder",), hparams=("views", "views_per_frame"),
                   frozen_encoder=True, lr_scale=0.3)


def with_invariance(stages: tuple[Stage, ...], views: int) -> tuple[Stage, ...]:
    """``stages`` with the invariance stage last when ``views`` > 0: the later stages learn
    from the trained encoder's latents, and the encoder then learns to give every view
    those very latents, so what they learnt still holds."""
    return (*stages, INVARIANCE) if views > 0 else stages


IMAGE_PREDICTOR = Stage("predictor", None, "images", window_labels)
LATENT_PREDICTOR = Stage("predictor", None, "latents", window_labels, after=("encoder",))
