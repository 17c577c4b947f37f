"""Callbacks that turn a trained label predictor into a calibrated, bounded chance predictor.

``CalibrationCallback`` fits netcal calibrators on the cal split (one per horizon) and
keeps the lowest held-out ECE; ``ConformalCallback`` fits conformal bounds on the val
split, then, on test, reports ECE/Brier before and after calibration and the empirical
coverage and mean bound of both conformal methods. Nothing reported is measured on data
used to choose it: cal chooses calibrators, val fits bounds, test only reports.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import lightning as L
import numpy as np
import torch
from lightning.pytorch.loggers import MLFlowLogger

from safepred.calibration.calibrators import CALIBRATORS, CRITERIA, select_calibrator
from safepred.calibration.conformal import (
    check_settings,
    concali,
    empirical_coverage,
    resplit_coverage,
)
from safepred.calibration.metrics import brier_score, ece
from safepred.errors import ConfigError


@dataclass
class CalibrationConfig:
    """Calibrator selection settings (``--calibration.*``)."""

    names: list[str] = field(default_factory=lambda: list(CALIBRATORS))
    holdout: float = 0.3
    bins: int = 10
    enir_max: int = 4000
    seed: int = 0
    folds: int = 3
    #: ece (lowest equal-count ECE, Brier among ties within noise), brier or logloss
    criterion: str = "ece"

    def __post_init__(self) -> None:
        if self.criterion not in CRITERIA:
            raise ConfigError(f"calibration.criterion must be one of {list(CRITERIA)}, got "
                              f"{self.criterion!r}")
        bad = [n for n in self.names if n not in CALIBRATORS]
        if bad:
            raise ConfigError(f"calibration.names {bad} unknown; choose from {list(CALIBRATORS)} "
                              "(the raw scores, 'none', always compete)")
        if not 0 < self.holdout < 1 or self.bins < 1 or self.folds < 2 or self.enir_max < 10:
            raise ConfigError("calibration: holdout must be in (0, 1), bins >= 1, folds >= 2, "
                              "enir_max >= 10")


@dataclass
class ConformalConfig:
    """Conformal bound settings (``--conformal.*``); the paper's are alpha 0.05, M 200, N 1000."""

    alpha: float = 0.05
    q: int = 10
    m: int = 200
    n: int = 1000
    methods: list[str] = field(default_factory=lambda: ["valid", "paper"])
    bins: int = 10
    seed: int = 0
    #: random halvings of the val + test episodes for the re-split coverage (0: off)
    resplits: int = 20

    def __post_init__(self) -> None:
        try:
            check_settings(self.alpha, self.q, self.m, self.n, self.methods)
        except ValueError as exc:
            raise ConfigError(f"{exc} (--conformal.*)") from None
        if self.bins < 1 or self.resplits < 0:
            raise ConfigError("conformal.bins must be >= 1 and conformal.resplits >= 0")


@torch.no_grad()
def predict_loader(task, loader) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw P(safe) (n, K), labels (n, K) and which labels are known (n, K) of every window
    in ``loader``, through ``task.logits`` (cached latents when the loader serves them)."""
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
    ds = loader.dataset
    groups = getattr(ds, "groups", None)
    return None if groups is None else np.asarray(groups)


def _mlflow(trainer: L.Trainer):
    logger = trainer.logger
    if isinstance(logger, MLFlowLogger) and trainer.is_global_zero:
        return logger.experiment, logger.run_id
    return None, None


class CalibrationCallback(L.Callback):
    """Fit and choose a calibrator per horizon on the cal split before testing."""

    def __init__(self, cal_loader, names: tuple[str, ...] = CALIBRATORS, holdout: float = 0.3,
                 bins: int = 10, enir_max: int = 4000, seed: int = 0, folds: int = 3,
                 criterion: str = "ece") -> None:
        self.cal_loader, self.names, self.holdout = cal_loader, tuple(names), holdout
        self.bins, self.enir_max, self.seed, self.folds = bins, enir_max, seed, folds
        self.criterion = criterion

    def on_test_start(self, trainer, pl_module) -> None:
        p, y, known = predict_loader(pl_module, self.cal_loader)
        groups = episodes_of(self.cal_loader)
        pl_module.selections = []
        for j in range(p.shape[1]):
            ok = known[:, j]
            pl_module.selections.append(select_calibrator(
                p[ok, j], y[ok, j], self.names, self.holdout, self.bins, self.enir_max,
                self.seed, None if groups is None else groups[ok], self.folds, self.criterion))
        # as lookup tables: what is reported is exactly what is saved and deployed
        pl_module.calibrators = [s.chosen.as_table() for s in pl_module.selections]
        client, run_id = _mlflow(trainer)
        if client is None:
            return
        for k, sel in zip(pl_module.horizons, pl_module.selections, strict=True):
            client.set_tag(run_id, f"calibrator_k{k}", sel.chosen.name)
            for name, res in sel.candidates.items():
                for metric in ("ece", "brier", "logloss"):
                    if metric in res:
                        client.log_metric(run_id, f"calibration/{name}_{metric}_k{k}",
                                          float(res[metric]))
            client.log_text(run_id, json.dumps(sel.candidates, indent=2),
                            f"calibration/candidates_k{k}.json")
        client.set_tag(run_id, "calibrator", ",".join(c.name for c in pl_module.calibrators))
        if "enir" in self.names:
            client.set_tag(run_id, "enir_subsample", str(self.enir_max))


def _test_episodes(trainer: L.Trainer) -> np.ndarray | None:
    loaders = trainer.test_dataloaders
    if isinstance(loaders, (list, tuple)):
        loaders = loaders[0] if len(loaders) == 1 else None
    return episodes_of(loaders) if loaders is not None else None


class ConformalCallback(L.Callback):
    """Fit bounds on val (both methods), report calibration and coverage on test."""

    def __init__(self, val_loader, alpha: float = 0.05, q: int = 10, m: int = 200,
                 n: int = 1000, methods: tuple[str, ...] = ("valid", "paper"),
                 bins: int = 10, seed: int = 0, resplits: int = 20) -> None:
        self.val_loader, self.alpha, self.q, self.m, self.n = val_loader, alpha, q, m, n
        self.methods, self.bins, self.seed = tuple(methods), bins, seed
        self.resplits = resplits

    def on_test_start(self, trainer, pl_module) -> None:
        p, y, known = predict_loader(pl_module, self.val_loader)
        groups = episodes_of(self.val_loader)
        self._val = p, y, known, groups
        cals = getattr(pl_module, "calibrators", None)
        pl_module.bounds = {}
        for method in self.methods:
            per_k = []
            for j in range(p.shape[1]):
                ok = known[:, j]
                g = cals[j](p[ok, j]) if cals else p[ok, j]
                q = max(1, min(self.q, len(g) // 2))
                per_k.append(concali(g, y[ok, j], self.alpha, q, self.m, self.n, method,
                                     self.seed + j, None if groups is None else groups[ok]))
            pl_module.bounds[method] = per_k

    def on_test_end(self, trainer, pl_module) -> None:
        p, y = pl_module.last_probs, pl_module.last_labels
        known = getattr(pl_module, "last_known", np.ones(p.shape, bool))
        cals = getattr(pl_module, "calibrators", None)
        results: dict[str, float] = {}
        figures = []
        for j, k in enumerate(pl_module.horizons):
            ok = known[:, j]
            pj, yj = p[ok, j], y[ok, j]
            g = cals[j](pj) if cals else pj
            results[f"test/ece_raw_k{k}"] = ece(pj, yj, self.bins)
            results[f"test/ece_calibrated_k{k}"] = ece(g, yj, self.bins)
            results[f"test/brier_raw_k{k}"] = brier_score(pj, yj)
            results[f"test/brier_calibrated_k{k}"] = brier_score(g, yj)
            results[f"test/windows_k{k}"] = float(ok.sum())
            results[f"test/unsafe_fraction_k{k}"] = float(1 - yj.mean()) if len(yj) else np.nan
            per_bin = {}
            for method, bounds in pl_module.bounds.items():
                cov = empirical_coverage(bounds[j], g, yj, self.seed + 100 + j)
                results[f"conformal/{method}/coverage_k{k}"] = float(cov["coverage"])
                results[f"conformal/{method}/mean_bound_k{k}"] = bounds[j].mean_bound
                per_bin[method] = cov["per_bin"]
            figures.append((k, reliability_figure(pj, g, yj, pl_module.bounds, j, k,
                                                  self.bins, per_bin)))
        for method in pl_module.bounds:
            cov = [results[f"conformal/{method}/coverage_k{k}"] for k in pl_module.horizons]
            results[f"conformal/{method}/coverage"] = float(np.nanmean(cov))
        results.update(self._resplit(trainer, pl_module, p, y))
        pl_module.calibration_results = results
        client, run_id = _mlflow(trainer)
        if client is None:
            return
        for key, value in results.items():
            if np.isfinite(value):
                client.log_metric(run_id, key, float(value))
        tables = {m: {f"k{k}": b[j].table() for j, k in enumerate(pl_module.horizons)}
                  for m, b in pl_module.bounds.items()}
        client.log_text(run_id, json.dumps(tables, indent=2), "conformal/bounds.json")
        for k, fig in figures:
            client.log_figure(run_id, fig, f"figures/reliability_k{k}.png")

    def _resplit(self, trainer, pl_module, p_test, y_test) -> dict[str, float]:
        """Coverage over random halvings of the val + test episodes (see
        ``resplit_coverage``); the calibrators stay those chosen on cal."""
        pv, yv, kv, gv = self._val
        gt = _test_episodes(trainer)
        if self.resplits <= 0 or gv is None or gt is None or len(gt) != len(p_test):
            return {}
        p = np.concatenate([pv, p_test])
        y = np.concatenate([yv, y_test])
        kt = getattr(pl_module, "last_known", np.ones(p_test.shape, bool))
        known = np.concatenate([kv, kt])
        groups = np.concatenate([gv, gt])  # global unit ids, disjoint by split
        if len(np.unique(groups)) < 4:
            return {}
        cals = getattr(pl_module, "calibrators", None)
        out: dict[str, float] = {}
        for method in pl_module.bounds:
            covs = []
            for j, k in enumerate(pl_module.horizons):
                ok = known[:, j]
                g = cals[j](p[ok, j]) if cals else p[ok, j]
                res = resplit_coverage(g, y[ok, j], groups[ok], self.alpha, self.q, self.m,
                                       self.n, method, self.resplits, self.seed + j)
                for key, value in res.items():
                    out[f"conformal/{method}/resplit_{key}_k{k}"] = value
                covs.append(res["coverage"])
            out[f"conformal/{method}/resplit_coverage"] = float(np.mean(covs))
        return out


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
