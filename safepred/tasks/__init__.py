"""LightningModules that train the predictor family (one per model type)."""

from safepred.tasks.base import SafetyTask
from safepred.tasks.composite import CompositeImageTask, CompositeLatentTask
from safepred.tasks.monolithic import MonolithicCNNTask, MonolithicSequenceTask

__all__ = ["CompositeImageTask", "CompositeLatentTask", "MonolithicCNNTask",
           "MonolithicSequenceTask", "SafetyTask"]
