"""The LightningModule that trains any predictor of the family, stage by stage."""

from safepred.tasks.base import SafetyTask

__all__ = ["SafetyTask"]
