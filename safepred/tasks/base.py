"""``SafetyTask``: the shared base of every family's LightningModule; it trains one stage
of a predictor at a time and tests the whole pipeline.

``stage`` names the stage being trained; the family's task declares its predictors'
stages (``stages_of``; ``tasks.stages``): the part each trains, what it reads and its
loss. A predictor names the task of its family (``SafetyPredictor.task``), and
``task_for`` builds it: that is what a config's ``model`` section builds. Losses are on
logits (BCE-with-logits = 2-class cross-entropy, no softmax before the loss). Testing runs
the full window -> P(safe) call, over cached latents when the batch has them, and reports
F1 / FPR / ECE / Brier per horizon through torchmetrics (raw and, once the pipeline's
calibration is fitted, calibrated). Labels a censored episode end leaves unknown
(``mask`` 0) enter no loss and no metric.
"""

from __future__ import annotations

from typing import Any

import lightning as L
import numpy as np
import torch
from torch import nn

from safepred.calibration.metrics import safety_metrics
from safepred.calibration.postprocess import PostProcessor
from safepred.errors import DataError
from safepred.imports import dotted
from safepred.models.predictors import SafetyPredictor, window_logits
from safepred.tasks.stages import IMAGE_PREDICTOR, Stage


class SafetyTask(L.LightningModule):
    """The shared base of every family's task: trains the predictor stage by stage and
    tests the whole pipeline. A config builds the family's own through ``task_for``, which
    takes the same arguments (``predictor``, ``horizons``, ``lr``, ``lr_factor``,
    ``lr_patience``, ``threshold``).

    Attributes:
        postprocessor: the pipeline's ``PostProcessor`` (calibration, bounds, alarms,
            shift score), fitted by ``PostProcessCallback`` when testing starts and applied
            in ``test_step``; the fit replaces it with one of its configured settings.
    """

    def __init__(self, predictor: SafetyPredictor, horizons: list[int], lr: float = 1e-3,
                 lr_factor: float = 0.1, lr_patience: int = 5, threshold: float = 0.5) -> None:
        super().__init__()
        self.save_hyperparameters(ignore=["predictor"])
        family = dotted(getattr(predictor, "task", "safepred.tasks.SafetyTask"), "task")
        if not isinstance(self, family):
            raise ValueError(f"{type(predictor).__name__} is trained by {family.__name__}, not "
                             f"{type(self).__name__}: build it with safepred.tasks.task_for")
        if predictor.horizons != len(horizons):
            raise ValueError(f"the predictor has {predictor.horizons} outputs for "
                             f"{len(horizons)} horizons {list(horizons)}")
        self.predictor = predictor
        self.horizons = list(horizons)
        self.lr, self.lr_factor, self.lr_patience = lr, lr_factor, lr_patience
        self.threshold = threshold
        self.postprocessor = PostProcessor(threshold=threshold)
        self._stage: str | None = None
        k = len(self.horizons)
        # early-stopping split: a window stage scores every horizon, a step stage one label
        self.stop_metrics = nn.ModuleDict({
            "windows": safety_metrics(k, threshold), "steps": safety_metrics(1, threshold)})
        self.test_metrics = nn.ModuleDict({
            "raw": safety_metrics(k, threshold), "calibrated": safety_metrics(k, threshold)})

    @property
    def out_steps(self) -> int:
        """Latents per horizon that reach the evaluator (1 unless the predictor says)."""
        return self.predictor.out_steps

    def stages_of(self, predictor: nn.Module) -> tuple[Stage, ...]:
        """The training stages of ``predictor``, in order (what a family's task declares;
        here: those a predictor of its own declares, else the whole predictor at once)."""
        return tuple(getattr(predictor, "stages", None) or (IMAGE_PREDICTOR,))

    @property
    def stages(self) -> tuple[Stage, ...]:
        """The predictor's training stages, in order."""
        return self.stages_of(self.predictor)

    @property
    def current(self) -> Stage:
        """The declaration of the stage being trained (the last one when none is set)."""
        by_name = {s.name: s for s in self.stages}
        return by_name[self._stage] if self._stage in by_name else self.stages[-1]

    @property
    def stage(self) -> str:
        """The stage being trained; only its parameters require gradients, so the other
        parts cost no backward pass and DDP sees no unused parameters."""
        return self.current.name

    @stage.setter
    def stage(self, stage: str | Stage) -> None:
        name = stage.name if isinstance(stage, Stage) else stage
        if name not in {s.name for s in self.stages}:
            raise ValueError(f"{type(self.predictor).__name__} has no stage {name!r}; its "
                             f"stages: {[s.name for s in self.stages]}")
        self._stage = name
        trained = {id(q) for q in self.stage_parameters()}
        for q in self.predictor.parameters():
            q.requires_grad_(id(q) in trained)

    def stage_module(self, stage: str) -> nn.Module:
        """The part of the predictor that ``stage`` trains."""
        return self._declared(stage).trained(self.predictor)

    def stage_inputs(self, stage: str) -> tuple[str, ...]:
        """The earlier stages whose weights ``stage``'s training data depend on."""
        return self._declared(stage).after

    def stage_spec(self, stage: str) -> dict[str, Any]:
        """What decides ``stage``'s trained weights, besides its inputs, data and trainer:
        the module's architecture and the stage's own training hyperparameters."""
        module = self.stage_module(stage)
        hp = {**getattr(self.predictor, "_init_arguments", {}), **dict(self.hparams)}
        names = ("lr", "lr_factor", "lr_patience", *self._declared(stage).hparams)
        return {"module": f"{type(module).__name__}: {module!r}",
                "hparams": {n: hp.get(n) for n in names}}

    def _declared(self, stage: str) -> Stage:
        for s in self.stages:
            if s.name == stage:
                return s
        raise ValueError(f"no stage {stage!r}; stages: {[s.name for s in self.stages]}")

    def monitor(self) -> str:
        """The metric early stopping, checkpointing and the LR schedule watch."""
        return f"{self.stage}/val_loss"

    def train(self, mode: bool = True):
        super().train(mode)
        encoder = self.predictor.encoder
        if encoder is not None and self.current.frozen_encoder:
            encoder.eval()  # a trained encoder stays frozen (BatchNorm statistics included)
        return self

    def stage_parameters(self) -> list[nn.Parameter]:
        """The parameters the current stage optimises."""
        return self.current.parameters(self.predictor)

    def configure_optimizers(self) -> dict[str, Any]:
        opt = torch.optim.Adam(self.stage_parameters(), lr=self.lr * self.current.lr_scale)
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=self.lr_factor,
                                                           patience=self.lr_patience)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "monitor": self.monitor()}}

    @staticmethod
    def _check(batch: dict[str, torch.Tensor]) -> None:
        for key, value in batch.items():
            if value.is_floating_point() and not torch.isfinite(value).all():
                raise DataError(f"non-finite values (NaN/inf) in batch field {key!r}; check the "
                                "episode store (re-collect or re-decode the affected episodes)")

    def logits(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The whole predictor's logits (B, K), over cached latents when the batch has them."""
        return window_logits(self.predictor, batch)

    def _common_step(self, batch: dict[str, torch.Tensor], split: str) -> torch.Tensor:
        self._check(batch)
        stage = self.current
        loss, logits = stage.loss(self.predictor, batch)
        bs = len(next(iter(batch.values())))
        self.log(f"{stage.name}/{split}_loss", loss, prog_bar=True, batch_size=bs,
                 sync_dist=split != "train")
        if logits is not None and split != "train":
            self.stop_metrics[stage.samples].update(
                torch.sigmoid(logits.detach()), batch["labels"], batch.get("mask"))
        return loss

    def training_step(self, batch, batch_idx):
        return self._common_step(batch, "train")

    def validation_step(self, batch, batch_idx):
        return self._common_step(batch, "val")

    def on_validation_epoch_end(self) -> None:
        if self.current.samples not in self.stop_metrics:
            return  # a stage of no labels (the invariance stage)
        metrics = self.stop_metrics[self.current.samples]
        if metrics["f1"].update_count:
            names = self.horizons if self.current.samples == "windows" else [0]
            self._log_per_horizon(metrics.compute(), f"{self.stage}/val", names)
        metrics.reset()

    def test_step(self, batch, batch_idx) -> dict[str, torch.Tensor]:
        """Scores the window and applies the fitted post-processor; returns raw and
        calibrated P(safe), the alarms, labels and which labels are known (what
        ``PostProcessCallback`` gathers for its report)."""
        self._check(batch)
        probs = torch.sigmoid(self.logits(batch))
        known = batch.get("mask", torch.ones_like(batch["labels"])) > 0
        self.test_metrics["raw"].update(probs, batch["labels"], known)
        out = {"probs": probs.detach().cpu(), "labels": batch["labels"].cpu(),
               "known": known.cpu()}
        if self.postprocessor.fitted:
            answer = self.postprocessor(probs.detach().cpu().numpy().astype(np.float64))
            calibrated = torch.as_tensor(answer["p_safe"], dtype=probs.dtype)
            self.test_metrics["calibrated"].update(calibrated.to(probs.device),
                                                   batch["labels"], known)
            out.update(calibrated=calibrated, lower=torch.as_tensor(answer["lower"]),
                       alarm=torch.as_tensor(answer["alarm"]))
        return out

    def on_test_epoch_end(self) -> None:
        raw = self.test_metrics["raw"].compute()
        self._log_per_horizon({"f1": raw["f1"], "fpr": raw["fpr"], "ece_raw": raw["ece"],
                               "brier_raw": raw["brier"]}, "test", self.horizons)
        if self.test_metrics["calibrated"]["f1"].update_count:
            cal = self.test_metrics["calibrated"].compute()
            self._log_per_horizon({"ece_calibrated": cal["ece"],
                                   "brier_calibrated": cal["brier"]}, "test", self.horizons)
        for metrics in self.test_metrics.values():
            metrics.reset()

    def _log_per_horizon(self, values: dict[str, torch.Tensor], prefix: str,
                         horizons: list[int]) -> None:
        for name, per_k in values.items():
            per_k = per_k.reshape(-1)  # torchmetrics squeezes a single horizon to a scalar
            for j, k in enumerate(horizons):
                # NaN (e.g. FPR without unsafe windows) is logged too: MLflow stores it
                self.log(f"{prefix}/{name}_k{k}", float(per_k[j]))


def task_for(predictor: SafetyPredictor, horizons: list[int], lr: float = 1e-3,
             lr_factor: float = 0.1, lr_patience: int = 5, threshold: float = 0.5
             ) -> SafetyTask:
    """The LightningModule of ``predictor``'s family (``predictor.task``), training it.

    In a config the predictor is a nested ``class_path`` (its ``horizons``, ``image_size``
    and ``action_dim`` come from the data)::

        model:
          predictor:
            class_path: safepred.models.MonolithicSequence
            init_args: {kind: transformer}

    Args:
        predictor: the plain torch predictor to train, stage by stage.
        horizons: the k values (one output per horizon, metric names use them).
        lr: Adam learning rate.
        lr_factor, lr_patience: ReduceLROnPlateau on the stage's validation loss.
        threshold: P(safe) above which a sample is labelled safe for F1/FPR.
    """
    family = dotted(getattr(predictor, "task", "safepred.tasks.SafetyTask"), "task")
    if not (isinstance(family, type) and issubclass(family, SafetyTask)):
        raise ValueError(f"{type(predictor).__name__}.task names {family!r}, which is not a "
                         "SafetyTask subclass")
    return family(predictor, horizons, lr, lr_factor, lr_patience, threshold)
