"""``SafetyTask``: trains one stage of a predictor at a time and tests the whole pipeline.

``stage`` names what ``training_step`` optimises: ``encoder`` (VAE/VQ-VAE loss),
``forecaster`` (MSE on true future latents, or cross-entropy on future codes),
``evaluator`` (cross-entropy on safety labels of real frames or true latents) or
``predictor`` (cross-entropy of the predictor's logits at every horizon). Losses are on
logits (BCE-with-logits = 2-class cross-entropy, no softmax before the loss). Testing
runs the full window -> P(safe) call, over cached latents when the batch has them.
Labels a censored episode end leaves unknown (``mask`` 0) enter no loss and no metric.
"""

from __future__ import annotations

from typing import Any

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F

from safepred.calibration.metrics import f1_score, false_positive_rate
from safepred.errors import DataError
from safepred.models.predictors import SafetyPredictor


class SafetyTask(L.LightningModule):
    """Base task. Subclasses build ``self.predictor`` from their init args.

    Args:
        horizons: the k values (one output per horizon, metric names use them).
        lr: Adam learning rate.
        lr_factor, lr_patience: ReduceLROnPlateau on the stage's validation loss.
        threshold: P(safe) above which a sample is labelled safe for F1/FPR.
    """

    predictor: SafetyPredictor

    def __init__(self, horizons: list[int], lr: float = 1e-3, lr_factor: float = 0.1,
                 lr_patience: int = 5, threshold: float = 0.5) -> None:
        super().__init__()
        self.horizons = list(horizons)
        self.lr, self.lr_factor, self.lr_patience = lr, lr_factor, lr_patience
        self.threshold = threshold
        self._stage = "predictor"
        self._outputs: dict[str, list[tuple[torch.Tensor, torch.Tensor]]] = {}

    #: hyperparameters that change how a stage trains without changing its modules' shapes
    #: (shapes are covered by the module's own ``repr``)
    stage_hparams: dict[str, tuple[str, ...]] = {
        "encoder": ("kl_weight",), "forecaster": ("out_steps",), "evaluator": ("out_steps",)}

    @property
    def stages(self) -> tuple[str, ...]:
        return self.predictor.stages

    @property
    def stage(self) -> str:
        """The stage being trained; only its parameters require gradients, so the other
        parts cost no backward pass and DDP sees no unused parameters."""
        return self._stage

    @stage.setter
    def stage(self, stage: str) -> None:
        self._stage = stage
        if "predictor" not in self._modules:
            return
        trained = {id(q) for q in self.stage_parameters()}
        for q in self.predictor.parameters():
            q.requires_grad_(id(q) in trained)

    def stage_module(self, stage: str) -> torch.nn.Module:
        """The part of the predictor that ``stage`` trains (``predictor``: all of it)."""
        return self.predictor if stage == "predictor" else getattr(self.predictor, stage)

    def stage_inputs(self, stage: str) -> tuple[str, ...]:
        """The earlier stages whose weights ``stage``'s training data depend on."""
        if stage == "encoder" or getattr(self.predictor, "encoder", None) is None:
            return ()
        if stage == "evaluator" and not hasattr(self.predictor.evaluator, "rnn"):
            return ()  # an image evaluator learns from real labelled frames only
        return ("encoder",)

    def stage_spec(self, stage: str) -> dict[str, Any]:
        """What decides ``stage``'s trained weights, besides its inputs, data and trainer:
        the module's architecture and the stage's own training hyperparameters."""
        module = self.stage_module(stage)
        hp = dict(self.hparams)
        names = ("lr", "lr_factor", "lr_patience", *self.stage_hparams.get(stage, ()))
        return {"module": f"{type(module).__name__}: {module!r}",
                "hparams": {n: hp.get(n) for n in names}}

    def monitor(self) -> str:
        """The metric early stopping, checkpointing and the LR schedule watch."""
        return f"{self.stage}/val_loss"

    def train(self, mode: bool = True):
        super().train(mode)
        encoder = getattr(self.predictor, "encoder", None)
        if encoder is not None and self.stage != "encoder":
            encoder.eval()  # a trained encoder stays frozen (BatchNorm statistics included)
        return self

    def stage_parameters(self) -> list[torch.nn.Parameter]:
        p = self.predictor
        if self.stage == "encoder":
            return list(p.encoder.parameters())
        if self.stage == "forecaster":
            return list(p.forecaster.parameters())
        if self.stage == "evaluator":
            return list(p.evaluator.parameters())
        encoder = getattr(p, "encoder", None)
        enc = {id(q) for q in encoder.parameters()} if encoder is not None else set()
        return [q for q in p.parameters() if id(q) not in enc]

    def configure_optimizers(self) -> dict[str, Any]:
        params = self.stage_parameters()
        opt = torch.optim.Adam(params, lr=self.lr)
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=self.lr_factor,
                                                           patience=self.lr_patience)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "monitor": self.monitor()}}

    @staticmethod
    def _check(batch: dict[str, torch.Tensor]) -> None:
        for key, value in batch.items():
            if value.is_floating_point() and not torch.isfinite(value).all():
                raise DataError(f"non-finite values (NaN/inf) in batch field {key!r}; check the "
                                "episode store (re-collect or re-decode the affected episodes)")

    @staticmethod
    def _weighted_mean(values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Mean of ``values`` weighed by ``weights`` (B, K), broadcast over trailing dims."""
        w = weights.view(*weights.shape, *[1] * (values.dim() - weights.dim())).expand_as(values)
        return (values * w).sum() / w.sum().clamp_min(1e-8)

    @classmethod
    def _bce(cls, logits: torch.Tensor, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Cross-entropy over the known labels only, weighed per horizon and class when the
        batch carries weights (masked labels weigh nothing)."""
        y = batch["labels"]
        w = batch.get("weight", batch.get("mask", torch.ones_like(y)))
        loss = F.binary_cross_entropy_with_logits(logits, y, reduction="none")
        return cls._weighted_mean(loss, w)

    def _loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor | None]:
        p = self.predictor
        if self.stage == "encoder":
            return p.encoder.loss(batch["images"][:, -1])["loss"], None
        if self.stage == "forecaster":
            out = p.forecaster(batch["latents"], batch["actions"])
            fm = batch.get("future_mask", torch.ones(out.shape[:2], device=out.device))
            if "future_codes" in batch and out.dim() == 5:
                ce = F.cross_entropy(out.movedim(-1, 1), batch["future_codes"], reduction="none")
                return self._weighted_mean(ce, fm), None
            return self._weighted_mean((out - batch["future"]).pow(2), fm), None
        if self.stage == "evaluator":
            if "latents" in batch:
                logits = p.evaluator(batch["latents"])[:, None]
            else:
                logits = p.evaluator(batch["images"][:, -1])
            return self._bce(logits, batch), logits
        logits = self.logits(batch)
        return self._bce(logits, batch), logits

    def logits(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The whole predictor's logits (B, K): over cached latents when the batch has them
        (each frame encoded once per episode, not once per window), else over images."""
        if "latents" in batch:
            return self.predictor.forward_latents(batch["latents"], batch["actions"])
        return self.predictor(batch["images"], batch["actions"])

    def _common_step(self, batch: dict[str, torch.Tensor], split: str) -> torch.Tensor:
        self._check(batch)
        loss, logits = self._loss(batch)
        bs = len(batch["labels"])
        self.log(f"{self.stage}/{split}_loss", loss, prog_bar=True, batch_size=bs,
                 sync_dist=split != "train")
        if logits is not None and split != "train":
            mask = batch.get("mask", torch.ones_like(batch["labels"]))
            self._outputs.setdefault(split, []).append(
                (torch.sigmoid(logits).detach().cpu(), batch["labels"].cpu(), mask.cpu()))
        return loss

    def training_step(self, batch, batch_idx):
        return self._common_step(batch, "train")

    def validation_step(self, batch, batch_idx):
        return self._common_step(batch, "val")

    def on_validation_epoch_end(self) -> None:
        self._log_label_metrics("val", f"{self.stage}/val")

    def test_step(self, batch, batch_idx):
        self._check(batch)
        probs = torch.sigmoid(self.logits(batch))
        mask = batch.get("mask", torch.ones_like(batch["labels"]))
        self._outputs.setdefault("test", []).append(
            (probs.cpu(), batch["labels"].cpu(), mask.cpu()))

    def on_test_epoch_end(self) -> None:
        self.test_results = self._log_label_metrics("test", "test")

    def _log_label_metrics(self, split: str, prefix: str) -> dict[str, float]:
        outs = self._outputs.pop(split, [])
        if not outs:
            return {}
        probs = torch.cat([o[0] for o in outs]).numpy()
        labels = torch.cat([o[1] for o in outs]).numpy()
        known = torch.cat([o[2] for o in outs]).numpy() > 0
        names = self.horizons if probs.shape[1] == len(self.horizons) else [0]
        results = {}
        for j, k in enumerate(names):
            y, pred = labels[known[:, j], j], probs[known[:, j], j] > self.threshold
            results[f"{prefix}/f1_k{k}"] = f1_score(y, pred)
            results[f"{prefix}/fpr_k{k}"] = false_positive_rate(y, pred)
        for key, value in results.items():
            if not np.isnan(value):
                self.log(key, float(value))
        self.last_probs, self.last_labels, self.last_known = probs, labels, known
        return results
