"""The monolithic family's LightningModule: one network from the window to P(safe) at
every horizon. ``MonolithicCNN`` trains end to end on its windows' images; a
``MonolithicSequence`` trains its encoder first, then the sequence model and head on the
encoder's cached latents (then the invariance stage where it has ``views``)."""

from __future__ import annotations

from torch import nn

from safepred.tasks.base import SafetyTask
from safepred.tasks.stages import (
    ENCODER,
    IMAGE_PREDICTOR,
    LATENT_PREDICTOR,
    Stage,
    with_invariance,
)


class MonolithicTask(SafetyTask):
    """Trains the monolithic predictors (``MonolithicCNN``, ``MonolithicSequence``)."""

    def stages_of(self, predictor: nn.Module) -> tuple[Stage, ...]:
        if predictor.encoder is None:
            return (IMAGE_PREDICTOR,)
        return with_invariance((ENCODER, LATENT_PREDICTOR), predictor.views)
