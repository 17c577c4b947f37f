"""Plain torch models (no Lightning, no MLflow): encoders, forecasters, evaluators, predictors."""

from safepred.models.encoders import VAE, VQVAE
from safepred.models.evaluators import CNNEvaluator, LatentEvaluator
from safepred.models.forecasters import LatentForecaster, SequenceModel
from safepred.models.predictors import (
    CompositeImagePredictor,
    CompositeLatentPredictor,
    MonolithicCNN,
    MonolithicSequence,
    SafetyPredictor,
)
from safepred.models.spec import build, spec_of

__all__ = ["VAE", "VQVAE", "CNNEvaluator", "CompositeImagePredictor", "CompositeLatentPredictor",
           "LatentEvaluator", "LatentForecaster", "MonolithicCNN", "MonolithicSequence",
           "SafetyPredictor", "SequenceModel", "build", "spec_of"]
