"""The LightningModules that train the predictor families, one per family, over the shared
``SafetyTask`` (stage by stage, the test step and the post-processor); ``task_for`` builds
a predictor's own."""

from safepred.tasks.base import SafetyTask, task_for
from safepred.tasks.composite import CompositeImageTask, CompositeLatentTask
from safepred.tasks.monolithic import MonolithicTask

__all__ = ["CompositeImageTask", "CompositeLatentTask", "MonolithicTask", "SafetyTask",
           "task_for"]
