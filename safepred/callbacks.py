"""The callback that fits the task's ``PostProcessor`` and reports what it does on test.

``PostProcessCallback`` fits the post-processor once, when testing starts, in the order
it declares (``PostProcessor.STEPS``: calibration, bin count and alarms on cal, bounds on
val, the shift score on the cal frames' latents, the valid input domain on the training
frames), then reports on the test split what the
task's ``test_step`` answered with it: how calibration changed ECE (with episode-bootstrap
standard errors), coverage and mean bound of each conformal method, the alarm F1 / FPR,
and the reliability diagrams. It logs through ``trainer.logger``. Nothing reported is
measured on data used to choose it: cal chooses calibrators, bin counts and alarms, val
fits bounds, test only reports.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import lightning as L
import numpy as np
import torch
from lightning.pytorch.cli import SaveConfigCallback
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities import rank_zero_warn

from safepred.calibration.alarm import Debounce
from safepred.calibration.conformal import (
    VERDICTS,
    bin_report,
    empirical_coverage,
    resplit_coverage,
)
from safepred.calibration.metrics import (
    ece,
    ece_change,
    f1_score,
    false_positive_rate,
    fpr_at_recall,
)
from safepred.calibration.postprocess import PostProcessor, Scored
from safepred.evaluation import (
    counts,
    episode_metrics,
    served,
    window_metrics,
    windows_to_drives,
)


class SaveConfigToMLflow(SaveConfigCallback):
    """Save the resolved config as ``config.yaml`` of the MLflow run (LightningCLI's own
    callback asserts a log_dir, which MLFlowLogger on sqlite has not)."""

    _saved: set[str] = set()

    def save_config(self, trainer, pl_module, stage: str) -> None:
        logger = trainer.logger
        if not isinstance(logger, MLFlowLogger) or logger.run_id in self._saved:
            return
        text = self.parser.dump(self.config, skip_none=False)
        logger.experiment.log_text(logger.run_id, text, "config.yaml")
        self._saved.add(logger.run_id)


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


def gathered(outputs: list[dict[str, torch.Tensor]]) -> dict[str, np.ndarray]:
    """The test steps' outputs (raw P(safe), labels, known masks and, once the
    post-processor is fitted, calibrated P(safe), lower ends and alarms), each (n, K)."""
    keys = [k for k in outputs[0] if all(k in o for o in outputs)]
    return {k: torch.cat([o[k] for o in outputs]).numpy() for k in keys}


def episodes_of_test(trainer: L.Trainer, n: int) -> np.ndarray | None:
    """The episode (unit) of each of the ``n`` test samples, None when not known."""
    loaders = trainer.test_dataloaders
    if isinstance(loaders, (list, tuple)):
        loaders = loaders[0] if len(loaders) == 1 else None
    groups = episodes_of(loaders) if loaders is not None else None
    return groups if groups is not None and len(groups) == n else None


def scored(task, loader) -> Scored:
    """One split's raw scores, labels, known masks, episodes and the step each window ends
    at, through the task."""
    p, y, known = predict_loader(task, loader)
    ds = getattr(loader, "dataset", None)
    windows = getattr(ds, "windows", None)
    ends = None if windows is None else np.asarray(windows.end[ds.indices])
    return Scored(p, y, known, episodes_of(loader), ends)


class PostProcessCallback(L.Callback):
    """Fit ``pl_module.postprocessor`` on cal and val when testing starts; report on test.

    Args:
        cal_loader, val_loader: unshuffled window loaders of the cal and val splits.
        cal_latents: frame latents of the cal episodes (n, D) for the shift score, or None.
        test_truths: each test episode's (index: unsafe steps (T,), ended in a failure),
            for the per-drive report (``evaluation.episode_metrics``); None: none.
        fps: the system's steps per second (the report's seconds), or None.
        domain: the training frames' inputs of the valid input domain
            (``PostProcessor.fit_domain``'s arguments), or None.
    """

    def __init__(self, cal_loader, val_loader, cal_latents: np.ndarray | None = None,
                 test_truths: dict[int, tuple[np.ndarray, bool]] | None = None,
                 fps: float | None = None, domain: dict | None = None) -> None:
        self.cal_loader, self.val_loader, self.cal_latents = cal_loader, val_loader, cal_latents
        self.domain = domain
        #: each test episode's unsafe steps and failure end, for the episode-level report
        self.test_truths, self.fps = test_truths, fps
        self._test: list[dict[str, torch.Tensor]] = []
        self._val: Scored | None = None

    def on_test_start(self, trainer, pl_module) -> None:
        post: PostProcessor = pl_module.postprocessor
        cal = scored(pl_module, self.cal_loader)
        self._val = scored(pl_module, self.val_loader)
        post.fit(cal, self._val, self.cal_latents, self.domain, pl_module.horizons)
        self._log_fit(trainer, pl_module, cal)

    def _log_fit(self, trainer, pl_module, cal: Scored) -> None:
        post: PostProcessor = pl_module.postprocessor
        tags, metrics = {}, {}
        for j, k in enumerate(pl_module.horizons):
            # the selection split's F1 / FPR (held out from training and early stopping):
            # what a sweep or the champion rule compares, so that test chooses nothing
            ok = cal.known[:, j]
            pred = cal.probs[ok, j] > pl_module.threshold
            metrics[f"cal/f1_k{k}"] = f1_score(cal.labels[ok, j], pred)
            metrics[f"cal/fpr_k{k}"] = false_positive_rate(cal.labels[ok, j], pred)
            metrics[f"alarm/threshold_k{k}"] = post.alarm.thresholds[j]
        for k, sel in zip(pl_module.horizons, post.calibration.selections, strict=True):
            tags[f"calibrator_k{k}"] = sel.chosen.name
            for name, res in sel.candidates.items():
                key = re.sub(r"[^\w./ ]", "_", name)  # a class path's init args: MLflow-safe
                for metric in ("ece", "brier", "logloss"):
                    if metric in res:
                        metrics[f"calibration/{key}_{metric}_k{k}"] = float(res[metric])
            log_file(trainer, f"calibration/candidates_k{k}.json",
                     json.dumps(sel.candidates, indent=2))
        tags["calibrator"] = ",".join(c.name for c in post.calibration.calibrators)
        if "enir" in post.calibration.config.names:
            tags["enir_subsample"] = str(post.calibration.config.enir_max)
        if post.conformal.chosen_q:
            tags.update({f"conformal_q_k{k}": str(q)
                         for k, q in zip(pl_module.horizons, post.conformal.chosen_q,
                                         strict=True)})
        log_tags(trainer, tags)
        log_metrics(trainer, metrics)

    def on_test_epoch_start(self, trainer, pl_module) -> None:
        self._test = []

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx,
                          dataloader_idx: int = 0) -> None:
        self._test.append(outputs)

    def on_test_epoch_end(self, trainer, pl_module) -> None:
        if not self._test or not pl_module.postprocessor.fitted:
            return
        out, self._test = gathered(self._test), []
        results = {**self._calibration_report(trainer, pl_module, out),
                   **self._coverage_report(trainer, pl_module, out),
                   **self._alarm_report(pl_module, out),
                   **self._episode_report(trainer, pl_module, out)}
        pl_module.log_dict({k: float(v) for k, v in results.items()})

    def _episode_report(self, trainer, pl_module, out) -> dict[str, float]:
        """The served alarm per drive of the test split (``test/episodes/*``): incidents
        warned and how early, nuisance alarms, good runs interrupted, toggles."""
        loaders = trainer.test_dataloaders
        if isinstance(loaders, (list, tuple)):
            loaders = loaders[0] if len(loaders) == 1 else None
        ds = getattr(loaders, "dataset", None)
        windows = getattr(ds, "windows", None)
        if self.test_truths is None or windows is None:
            return {}
        if len(ds.indices) != len(out["alarm"]):  # a rank's share of the windows (DDP)
            rank_zero_warn("the per-drive report (test/episodes/*) needs every test window "
                           "on one process; it is left out of this run")
            return {}
        config = pl_module.postprocessor.alarm.config
        drives = served(windows_to_drives(out["alarm"].astype(bool), windows.episode[ds.indices],
                                          windows.end[ds.indices], self.test_truths,
                                          np.asarray(ds.groups)),
                        Debounce(config.debounce, config.clear_after))
        horizons = list(pl_module.horizons)
        if trainer.is_global_zero and drives:
            log_file(trainer, "figures/episodes_lead.png", lead_figure(drives, horizons))
        return episode_metrics(drives, horizons, self.fps, "test/episodes/")

    def _calibration_report(self, trainer, pl_module, out) -> dict[str, float]:
        """How calibration changed test ECE, with episode-bootstrap standard errors: a
        change within about two of them is noise of the test split."""
        p, g, y, known = out["probs"], out["calibrated"], out["labels"], out["known"]
        groups = episodes_of_test(trainer, len(p))
        results = {}
        for j, k in enumerate(pl_module.horizons):
            ok = known[:, j]
            change = ece_change(p[ok, j], g[ok, j], y[ok, j],
                                None if groups is None else groups[ok], seed=j)
            for key in ("ece_change", "ece_change_se", "ece_raw_se", "ece_calibrated_se"):
                results[f"test/{key}_k{k}"] = change[key]
        return results

    def _alarm_report(self, pl_module, out) -> dict[str, float]:
        """Test F1 / FPR with an alarm as the "unsafe" call; the raw score's AUROC and its
        FPR at safe recall 0.9 (what the state oracle is compared on)."""
        alarms, y, known = out["alarm"].astype(bool), out["labels"], out["known"]
        results = {}
        for j, k in enumerate(pl_module.horizons):
            ok = known[:, j]
            results.update({f"test/{name}_k{k}": v for name, v in window_metrics(
                out["probs"][ok, j], y[ok, j], alarms[ok, j],
                keys=("f1_alarm", "fpr_alarm", "auroc")).items()})
            results[f"test/fpr_at_recall90_k{k}"] = fpr_at_recall(out["probs"][ok, j], y[ok, j])
        return results

    def _coverage_report(self, trainer, pl_module, out) -> dict[str, float]:
        """Coverage and mean bound of each conformal method on test, the reliability
        figures and the bounds tables."""
        conformal = pl_module.postprocessor.conformal
        c, bounds = conformal.config, conformal.bounds
        p, g_all, y, known = out["probs"], out["calibrated"], out["labels"], out["known"]
        groups = episodes_of_test(trainer, len(p))
        results: dict[str, float] = {}
        reports: dict[str, dict[str, list]] = {m: {} for m in bounds}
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
                if len(gj):  # resolution: the span in P(safe) of each window's bin
                    span = b[j].span(gj)
                    results[f"conformal/{method}/bin_span_mean_k{k}"] = float(span.mean())
                    results[f"conformal/{method}/bin_span_max_k{k}"] = float(span.max())
                per_bin[method] = cov["per_bin"]
                rows = bin_report(b[j], gj, yj, None if groups is None else groups[ok],
                                  seed=c.seed + 200 + j)
                reports[method][f"k{k}"] = rows
                for verdict in VERDICTS:
                    results[f"conformal/{method}/bins_{verdict}_k{k}"] = float(
                        sum(r["verdict"] == verdict for r in rows))
            log_file(trainer, f"figures/reliability_k{k}.png",
                     reliability_figure(pj, gj, yj, bounds, j, k, c.bins, per_bin))
        for method in bounds:
            cov = [results[f"conformal/{method}/coverage_k{k}"] for k in pl_module.horizons]
            results[f"conformal/{method}/coverage"] = float(np.nanmean(cov))
            for verdict in VERDICTS[1:]:
                results[f"conformal/{method}/bins_{verdict}"] = float(sum(
                    results[f"conformal/{method}/bins_{verdict}_k{k}"]
                    for k in pl_module.horizons))
            log_file(trainer, f"conformal/test_bins_{method}.json",
                     json.dumps(reports[method], indent=2))
            log_file(trainer, f"conformal/test_bins_{method}.md",
                     bins_table(reports[method]))
        log_tags(trainer, {"conformal_test": coverage_verdict(results, list(bounds))})
        results.update(self._resplit(trainer, pl_module, out))
        tables = {m: {f"k{k}": b[j].table() for j, k in enumerate(pl_module.horizons)}
                  for m, b in bounds.items()}
        log_file(trainer, "conformal/bounds.json", json.dumps(tables, indent=2))
        return results

    def _resplit(self, trainer, pl_module, out) -> dict[str, float]:
        """Coverage over random halvings of the val + test episodes (see
        ``resplit_coverage``); the calibrators stay those chosen on cal."""
        post: PostProcessor = pl_module.postprocessor
        c, val = post.conformal.config, self._val
        gt = episodes_of_test(trainer, len(out["probs"]))
        if c.resplits <= 0 or val is None or val.groups is None or gt is None:
            return {}
        g = np.concatenate([post.calibration(val.probs), out["calibrated"]])
        y = np.concatenate([val.labels, out["labels"]])
        known = np.concatenate([val.known, out["known"]])
        groups = np.concatenate([val.groups, gt])  # global unit ids, disjoint by split
        if len(np.unique(groups)) < 4:
            return {}
        results: dict[str, float] = {}
        for method in post.conformal.bounds:
            covs = []
            for j, k in enumerate(pl_module.horizons):
                ok = known[:, j]
                res = resplit_coverage(g[ok, j], y[ok, j], groups[ok], c.alpha,
                                       post.conformal.q_for(method, j), c.m, c.n, method,
                                       c.resplits, c.seed + j, c.min_episodes,
                                       c.max_span)
                for key, value in res.items():
                    results[f"conformal/{method}/resplit_{key}_k{k}"] = value
                covs.append(res["coverage"])
            results[f"conformal/{method}/resplit_coverage"] = float(np.mean(covs))
        return results


def coverage_verdict(results: dict[str, float], methods: list[str]) -> str:
    """One line for the run's tags: the served (first) method's bins on test."""
    if not methods:
        return "no bounds"
    m = "valid" if "valid" in methods else methods[0]
    beyond = int(results[f"conformal/{m}/bins_missed_beyond_noise"])
    within = int(results[f"conformal/{m}/bins_missed_within_noise"])
    if beyond:
        return f"{m}: {beyond} bin(s) missed beyond the test split's noise, {within} within it"
    if within:
        return f"{m}: every bin covered or missed within the test split's noise ({within})"
    return f"{m}: every bin covered"


def bins_table(report: dict[str, list]) -> str:
    """The per-bin test report as a Markdown table."""
    lines = ["| k | bin (P(safe)) | val windows / episodes | bound | test windows / episodes "
             "| chance | safe rate | gap (95 % episode bootstrap) | verdict |",
             "|---|---|---|---|---|---|---|---|---|"]
    for k, rows in report.items():
        for r in rows:
            gap = "" if "gap" not in r else \
                f"{r['gap']:+.3f} ({r['gap_low']:+.3f} to {r['gap_high']:+.3f})"
            rate = "" if "gap" not in r else f"{r['chance']:.3f} | {r['safe_rate']:.3f}"
            lines.append(f"| {k[1:]} | {r['lower_edge']:.4f}–{r['upper_edge']:.4f} | "
                         f"{r['val_windows']} / {r['val_episodes']} | {r['bound']:.3f} | "
                         f"{r['test_windows']} / {r['test_episodes']} | "
                         f"{rate or ' | '} | {gap} | {r['verdict'].replace('_', ' ')} |")
    return "\n".join(lines) + "\n"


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


def lead_figure(drives, horizons: list[int]):
    """How early the served alarm warned of each incident (``evaluation.counts``), a
    histogram of the lead per horizon, the unwarned incidents at lead 0."""
    from matplotlib.figure import Figure  # no pyplot: the caller's backend stays as it is

    fig = Figure(figsize=(4 * len(horizons), 3.2))
    axes = np.atleast_1d(fig.subplots(1, len(horizons)))
    for j, (ax, k) in enumerate(zip(axes, horizons, strict=True)):
        rows = counts(drives, j, k)
        leads = [x for r in rows for x in r["leads"]]
        missed = sum(r["incidents"] for r in rows) - len(leads)
        ax.hist([0] * missed + leads, bins=np.arange(0, k + 2) - 0.5 if k <= 40 else 20,
                color="tab:blue", edgecolor="k")
        ax.set(title=f"k={k}: {len(leads)} warned, {missed} not", xlabel="lead (steps)",
               ylabel="incidents", xlim=(-1, k + 1))
    fig.tight_layout()
    return fig
