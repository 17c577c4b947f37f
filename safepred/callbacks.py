"""Callbacks that turn a trained label predictor into a calibrated, bounded chance predictor.

They drive the pipeline's post-processors (``calibration.postprocess``) and keep no results
of their own: ``CalibrationCallback`` fits the ``Calibration`` on the cal split when testing
starts; ``ConformalCallback`` then fits the ``Conformal`` bounds on the val split (of the
calibrated scores: it needs the calibration fitted, and says so if it is not) and, at the
end of the test epoch, reports coverage and mean bound of each method on test. Both log
through ``trainer.logger``. Nothing reported is measured on data used to choose it: cal
chooses calibrators, val fits bounds, test only reports.
"""

from __future__ import annotations

import json

import lightning as L
import numpy as np
import torch

from safepred.calibration.conformal import empirical_coverage, resplit_coverage
from safepred.calibration.metrics import ece, ece_change, f1_score, false_positive_rate
from safepred.calibration.postprocess import (  # noqa: F401  (configs are part of this API)
    Alarm,
    Calibration,
    CalibrationConfig,
    Conformal,
    ConformalConfig,
)
from safepred.errors import ConfigError


@torch.no_grad()
def predict_loader(task, loader) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw P(safe) (n, K), labels (n, K) and which labels are known (n, K) of every window
    in ``loader``, through ``task.logits`` (cached latents when the loader serves them),
    on the task's device."""
    task.eval()
    device = next(task.parameters()).device
    probs, labels, known = [], [], []
    for batch in loader:
        batch = {k: v.to(device) for k, v in batch.items()}
        probs.append(torch.sigmoid(task.logits(batch)).cpu().numpy())
        labels.append(batch["labels"].cpu().numpy())
        known.append(batch.get("mask", torch.ones_like(batch["labels"])).cpu().numpy() > 0)
    return np.concatenate(probs), np.concatenate(labels), np.concatenate(known)


def episodes_of(loader) -> np.ndarray | None:
    """The independent unit (episode or block) of each sample of an unshuffled window
    loader (None if unknown)."""
    groups = getattr(loader.dataset, "groups", None)
    return None if groups is None else np.asarray(groups)


def log_metrics(trainer: L.Trainer, metrics: dict[str, float]) -> None:
    """Finite ``metrics`` to the trainer's logger (whatever logger it is)."""
    finite = {k: float(v) for k, v in metrics.items() if np.isfinite(v)}
    if trainer.logger is not None and trainer.is_global_zero and finite:
        trainer.logger.log_metrics(finite)


def log_tags(trainer: L.Trainer, tags: dict[str, str]) -> None:
    """``tags`` as run tags under MLflow, as hyperparameters under any other logger."""
    logger = trainer.logger
    if logger is None or not trainer.is_global_zero or not tags:
        return
    from lightning.pytorch.loggers import MLFlowLogger

    if isinstance(logger, MLFlowLogger):
        for k, v in tags.items():
            logger.experiment.set_tag(logger.run_id, k, v)
    else:
        logger.log_hyperparams(tags)


def log_file(trainer: L.Trainer, name: str, content) -> None:
    """A text (str) or matplotlib figure to the run: an MLflow artifact under MLflow, a file
    in the logger's ``log_dir`` otherwise."""
    logger = trainer.logger
    if logger is None or not trainer.is_global_zero:
        return
    from pathlib import Path

    from lightning.pytorch.loggers import MLFlowLogger

    if isinstance(logger, MLFlowLogger):
        (logger.experiment.log_text if isinstance(content, str) else
         logger.experiment.log_figure)(logger.run_id, content, name)
        return
    folder = getattr(logger, "log_dir", None)
    if folder:
        path = Path(folder) / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, str):
            path.write_text(content)
        else:
            content.savefig(path)


def gathered(outputs: list[dict[str, torch.Tensor]]) -> tuple[np.ndarray, ...]:
    """Raw P(safe), labels and known masks (each (n, K)) of the test steps' outputs."""
    return tuple(torch.cat([o[key] for o in outputs]).numpy()
                 for key in ("probs", "labels", "known"))


class CollectsTestOutputs(L.Callback):
    """Keeps the test steps' outputs of one test epoch for a callback that reports on them
    at its end (``take``): the one place that collects them."""

    def __init__(self) -> None:
        self._test: list[dict[str, torch.Tensor]] = []

    def on_test_epoch_start(self, trainer, pl_module) -> None:
        self._test = []

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx,
                          dataloader_idx: int = 0) -> None:
        self._test.append(outputs)

    def take(self) -> tuple[np.ndarray, ...] | None:
        """The epoch's raw P(safe), labels and known masks (``gathered``), then forgotten;
        None when no test step ran."""
        if not self._test:
            return None
        out, self._test = gathered(self._test), []
        return out


def episodes_of_test(trainer: L.Trainer, n: int) -> np.ndarray | None:
    """The episode (unit) of each of the ``n`` test samples, None when not known."""
    loaders = trainer.test_dataloaders
    if isinstance(loaders, (list, tuple)):
        loaders = loaders[0] if len(loaders) == 1 else None
    groups = episodes_of(loaders) if loaders is not None else None
    return groups if groups is not None and len(groups) == n else None


class CalibrationCallback(CollectsTestOutputs):
    """Fit ``calibration`` (a calibrator per horizon) on the cal split before testing; after
    the test epoch, report how calibration changed test ECE, with episode-bootstrap
    standard errors (``test/ece_change_k*``, ``test/ece_change_se_k*``, ...): a change
    within about two of them is noise of the test split, not the calibrator's doing."""

    def __init__(self, calibration: Calibration, cal_loader) -> None:
        super().__init__()
        self.calibration, self.cal_loader = calibration, cal_loader

    def on_test_epoch_end(self, trainer, pl_module) -> None:
        taken = self.take()
        if taken is None or not self.calibration.fitted:
            return
        p, y, known = taken
        groups = episodes_of_test(trainer, len(p))
        g = self.calibration(p)
        results = {}
        for j, k in enumerate(pl_module.horizons):
            ok = known[:, j]
            change = ece_change(p[ok, j], g[ok, j], y[ok, j],
                                None if groups is None else groups[ok], seed=j)
            for key in ("ece_change", "ece_change_se", "ece_raw_se", "ece_calibrated_se"):
                results[f"test/{key}_k{k}"] = change[key]
        pl_module.log_dict({k: float(v) for k, v in results.items()})

    def on_test_start(self, trainer, pl_module) -> None:
        p, y, known = predict_loader(pl_module, self.cal_loader)
        self.calibration.fit(p, y, episodes_of(self.cal_loader), known)
        tags, metrics = {}, {}
        for j, k in enumerate(pl_module.horizons):
            # the selection split's F1 / FPR (held out from training and early stopping):
            # what a sweep or the champion rule compares, so that test chooses nothing
            ok = known[:, j]
            pred = p[ok, j] > pl_module.threshold
            metrics[f"cal/f1_k{k}"] = f1_score(y[ok, j], pred)
            metrics[f"cal/fpr_k{k}"] = false_positive_rate(y[ok, j], pred)
        for k, sel in zip(pl_module.horizons, self.calibration.selections, strict=True):
            tags[f"calibrator_k{k}"] = sel.chosen.name
            for name, res in sel.candidates.items():
                for metric in ("ece", "brier", "logloss"):
                    if metric in res:
                        metrics[f"calibration/{name}_{metric}_k{k}"] = float(res[metric])
            log_file(trainer, f"calibration/candidates_k{k}.json",
                     json.dumps(sel.candidates, indent=2))
        tags["calibrator"] = ",".join(c.name for c in self.calibration.calibrators)
        if "enir" in self.calibration.config.names:
            tags["enir_subsample"] = str(self.calibration.config.enir_max)
        log_tags(trainer, tags)
        log_metrics(trainer, metrics)


class ConformalCallback(CollectsTestOutputs):
    """Fit ``conformal`` on val (of calibrated scores when ``calibration`` is given; it must
    be fitted first, by ``CalibrationCallback``), report coverage on test."""

    def __init__(self, conformal: Conformal, val_loader,
                 calibration: Calibration | None = None, bins_loader=None) -> None:
        super().__init__()
        self.conformal, self.val_loader, self.calibration = conformal, val_loader, calibration
        #: where the valid method's bin count is chosen when ``q`` is null (cal, not val)
        self.bins_loader = bins_loader
        self._val: tuple | None = None

    def _calibrated(self, p: np.ndarray) -> np.ndarray:
        return self.calibration(p) if self.calibration is not None else p

    def on_test_epoch_start(self, trainer, pl_module) -> None:
        super().on_test_epoch_start(trainer, pl_module)
        # after every callback's on_test_start: either order of the two callbacks works
        if self.calibration is not None and not self.calibration.fitted:
            raise ConfigError("ConformalCallback needs the calibration fitted first (the "
                              "bounds are of calibrated scores): add CalibrationCallback with "
                              "the same Calibration to the trainer's callbacks")
        if self.conformal.config.q is None and self.bins_loader is not None:
            pc, yc, kc = predict_loader(pl_module, self.bins_loader)
            chosen = self.conformal.choose_bins(self._calibrated(pc), yc,
                                                episodes_of(self.bins_loader), kc)
            log_tags(trainer, {f"conformal_q_k{k}": str(q)
                               for k, q in zip(pl_module.horizons, chosen, strict=True)})
        p, y, known = predict_loader(pl_module, self.val_loader)
        groups = episodes_of(self.val_loader)
        self.conformal.fit(self._calibrated(p), y, groups, known)
        self._val = (p, y, known, groups)

    def on_test_epoch_end(self, trainer, pl_module) -> None:
        taken = self.take()
        if taken is None:
            return
        p, y, known = taken
        c, bounds = self.conformal.config, self.conformal.bounds
        g_all = self._calibrated(p)
        results: dict[str, float] = {}
        for j, k in enumerate(pl_module.horizons):
            ok = known[:, j]
            pj, gj, yj = p[ok, j], g_all[ok, j], y[ok, j]
            results[f"test/windows_k{k}"] = float(ok.sum())
            results[f"test/unsafe_fraction_k{k}"] = float(1 - yj.mean()) if len(yj) else np.nan
            per_bin = {}
            for method, b in bounds.items():
                cov = empirical_coverage(b[j], gj, yj, c.seed + 100 + j)
                results[f"conformal/{method}/coverage_k{k}"] = float(cov["coverage"])
                results[f"conformal/{method}/mean_bound_k{k}"] = b[j].mean_bound
                per_bin[method] = cov["per_bin"]
            log_file(trainer, f"figures/reliability_k{k}.png",
                     reliability_figure(pj, gj, yj, bounds, j, k, c.bins, per_bin))
        for method in bounds:
            cov = [results[f"conformal/{method}/coverage_k{k}"] for k in pl_module.horizons]
            results[f"conformal/{method}/coverage"] = float(np.nanmean(cov))
        results.update(self._resplit(trainer, pl_module, p, y, known))
        pl_module.log_dict({k: float(v) for k, v in results.items()})
        tables = {m: {f"k{k}": b[j].table() for j, k in enumerate(pl_module.horizons)}
                  for m, b in bounds.items()}
        log_file(trainer, "conformal/bounds.json", json.dumps(tables, indent=2))

    def _resplit(self, trainer, pl_module, p_test, y_test, k_test) -> dict[str, float]:
        """Coverage over random halvings of the val + test episodes (see
        ``resplit_coverage``); the calibrators stay those chosen on cal."""
        c = self.conformal.config
        pv, yv, kv, gv = self._val
        gt = episodes_of_test(trainer, len(p_test))
        if c.resplits <= 0 or gv is None or gt is None:
            return {}
        g = self._calibrated(np.concatenate([pv, p_test]))
        y = np.concatenate([yv, y_test])
        known = np.concatenate([kv, k_test])
        groups = np.concatenate([gv, gt])  # global unit ids, disjoint by split
        if len(np.unique(groups)) < 4:
            return {}
        out: dict[str, float] = {}
        for method in self.conformal.bounds:
            covs = []
            for j, k in enumerate(pl_module.horizons):
                ok = known[:, j]
                res = resplit_coverage(g[ok, j], y[ok, j], groups[ok], c.alpha,
                                       self.conformal.q_for(method, j), c.m, c.n, method,
                                       c.resplits, c.seed + j)
                for key, value in res.items():
                    out[f"conformal/{method}/resplit_{key}_k{k}"] = value
                covs.append(res["coverage"])
            out[f"conformal/{method}/resplit_coverage"] = float(np.mean(covs))
        return out


class AlarmCallback(CollectsTestOutputs):
    """Choose the alarm thresholds on cal (calibrated P(safe), or the lower ends of the
    fitted bounds) and report test F1 / FPR with an alarm as the "unsafe" call."""

    def __init__(self, alarm: Alarm, cal_loader, calibration: Calibration | None = None,
                 conformal: Conformal | None = None) -> None:
        super().__init__()
        self.alarm, self.cal_loader = alarm, cal_loader
        self.calibration, self.conformal = calibration, conformal

    def _scores(self, p: np.ndarray) -> np.ndarray:
        g = self.calibration(p) if self.calibration is not None else p
        if self.alarm.config.on == "lower":
            if self.conformal is None or not self.conformal.fitted:
                raise ConfigError("alarms on the lower end need the conformal bounds: add "
                                  "ConformalCallback with the same Conformal")
            g = np.stack([b.interval(g[:, j])[0]
                          for j, b in enumerate(self.conformal.deployed)], 1)
        return g

    def on_test_epoch_end(self, trainer, pl_module) -> None:
        # at the epoch's end the calibration and the bounds are fitted, whatever the order
        p, y, known = predict_loader(pl_module, self.cal_loader)
        self.alarm.fit(self._scores(p), y, episodes_of(self.cal_loader), known)
        taken = self.take()
        if taken is None:
            return
        pt, yt, kt = taken
        alarms = self.alarm(self._scores(pt))
        results = {}
        for j, k in enumerate(pl_module.horizons):
            ok = kt[:, j]
            results[f"test/f1_alarm_k{k}"] = f1_score(yt[ok, j], ~alarms[ok, j])
            results[f"test/fpr_alarm_k{k}"] = false_positive_rate(yt[ok, j], ~alarms[ok, j])
            results[f"alarm/threshold_k{k}"] = self.alarm.thresholds[j]
        pl_module.log_dict(results)


def reliability_figure(raw, cal, y, bounds, j, k, bins, per_bin):
    """Reliability diagrams before/after calibration with the conformal bounds, and the
    per-bin test coverage of each conformal method (like the paper's Figure 7)."""
    from matplotlib.figure import Figure  # no pyplot: the caller's backend stays as it is

    fig = Figure(figsize=(13, 4))
    axes = fig.subplots(1, 3)
    edges = np.linspace(0, 1, bins + 1)
    for ax, scores, title in ((axes[0], raw, "uncalibrated"), (axes[1], cal, "calibrated")):
        idx = np.clip((scores * bins).astype(int), 0, bins - 1)
        acc = [y[idx == b].mean() if (idx == b).any() else np.nan for b in range(bins)]
        ax.bar(edges[:-1], acc, width=1 / bins, align="edge", alpha=0.7, edgecolor="k",
               label="fraction safe")
        ax.plot([0, 1], [0, 1], "k--", lw=1)
        ax.set(title=f"{title}, k={k} (ECE {ece(scores, y, bins):.3f})", xlabel="P(safe)",
               ylabel="observed safe", xlim=(0, 1), ylim=(0, 1))
    for method in ("valid", "paper"):
        if method in bounds:
            b = bounds[method][j]
            mids = (b.edges[:-1] + b.edges[1:]) / 2
            axes[1].errorbar(mids, mids, yerr=b.bounds, fmt="o", ls="none", capsize=3,
                             label=f"bound ({method})", alpha=0.8)
    axes[1].legend(loc="upper left", fontsize=8)
    data = [v[np.isfinite(v)] for v in per_bin.values()]
    axes[2].boxplot(data, tick_labels=list(per_bin))
    axes[2].axhline(1 - bounds[next(iter(bounds))][j].alpha, color="r", ls="--", lw=1,
                    label="1 - alpha")
    axes[2].set(title="per-bin test coverage", ylim=(0, 1.02))
    axes[2].legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    return fig
