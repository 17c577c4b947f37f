"""Metrics with safe (1) as the positive class, one family: torchmetrics.

FPR = unsafe samples predicted safe / all unsafe samples: the dangerous error.

``F1``, ``FPR``, ``ECE`` and ``Brier`` are torchmetrics ``Metric``s per horizon (their
states are sums, so DDP ranks sync exactly); the task logs them as one collection
(``safety_metrics``). ``f1_score``, ``false_positive_rate``, ``ece`` and ``brier_score``
are thin wrappers that run the same metric on one column of numpy arrays, for the places
that hold no tensor (cal, alarms, replay, uda); ``auroc`` likewise wraps torchmetrics'
``binary_auroc``, ``fpr_at_recall`` reads the FPR at a set safe recall and ``f1_at_fpr``
the best F1 at a set FPR. Only the equal-count ECE (``adaptive``, what the calibrator
selection ranks by) and the log loss have no torchmetrics twin.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.stats import rankdata
from torchmetrics import Metric, MetricCollection
from torchmetrics.functional.classification import binary_auroc


def _one_column(metric_cls, probs, labels, *args) -> float:
    """``metric_cls`` (one horizon) over numpy ``probs`` and ``labels``, as a float. The
    arrays are this process's own, so it never syncs across DDP ranks (one rank alone may
    call it, as registration does)."""
    metric = metric_cls(1, *args, sync_on_compute=False)
    p = torch.as_tensor(np.asarray(probs, np.float64).reshape(-1, 1))
    y = torch.as_tensor(np.asarray(labels, np.float64).reshape(-1, 1))
    metric.update(p, y)
    return float(metric.compute().reshape(-1)[0])


def f1_score(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """F1 = 2TP / (2TP + FP + FN) of 0/1 predictions; 0 when there is no positive at all."""
    return _one_column(F1, np.asarray(y_pred, bool), y_true)


def false_positive_rate(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """FP / (FP + TN): the share of unsafe samples predicted safe (nan without unsafe ones)."""
    return _one_column(FPR, np.asarray(y_pred, bool), y_true)


def brier_score(p_safe: np.ndarray, y_true: np.ndarray) -> float:
    """Mean squared error between P(safe) and the outcome."""
    return _one_column(Brier, p_safe, y_true)


def auroc(p_safe: np.ndarray, y_true: np.ndarray) -> float:
    """Area under the ROC curve of P(safe) for the safe class (nan with one class only)."""
    y = np.asarray(y_true).astype(np.int64)
    if len(y) == 0 or y.min() == y.max():
        return float("nan")
    return float(binary_auroc(torch.as_tensor(np.asarray(p_safe, np.float32)),
                              torch.as_tensor(y)))


def score_auroc(scores: np.ndarray, positive: np.ndarray) -> float:
    """AUROC of an unbounded score (e.g. the shift score) for the ``positive`` class, from
    ranks (Mann-Whitney, ties counted half): no squashing into [0, 1], so large scores
    never tie (torchmetrics reads scores outside [0, 1] as logits and applies a sigmoid,
    which rounds every score above about 17 to 1 in float32)."""
    s, pos = np.asarray(scores, float), np.asarray(positive, bool)
    n1, n0 = int(pos.sum()), int((~pos).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    ranks = rankdata(s)
    return float((ranks[pos].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def fpr_at_recall(p_safe: np.ndarray, y_true: np.ndarray, recall: float = 0.9) -> float:
    """The FPR at the highest threshold on P(safe) whose safe recall reaches ``recall``: the
    unsafe share a rule lets pass when it must wave through that share of safe windows."""
    p, y = np.asarray(p_safe, float), np.asarray(y_true) > 0.5
    if not y.any() or y.all():
        return float("nan")
    need = max(1, int(np.ceil(recall * y.sum() - 1e-9)))  # safe windows to let through
    threshold = np.sort(p[y])[::-1][need - 1]
    # plain numpy: a torchmetrics compute would sync across DDP ranks, and a rank whose
    # split holds one class returns above without one
    return float(np.mean(p[~y] >= threshold))


def f1_at_fpr(p_safe: np.ndarray, y_true: np.ndarray, max_fpr: float) -> float:
    """The best F1 of a rule "safe iff P(safe) >= t" over the thresholds t whose FPR is at
    most ``max_fpr``: what a ranking can give at that rate of unsafe windows passed, with
    the threshold chosen on these very samples (so a reference, not a deployable rule).

    A rate is read as a count of unsafe samples (``max_fpr`` from a float32 metric may sit
    a hair below its own count); ``inf`` means no limit. Returns nan with one class only
    or a nan ``max_fpr``, and 0.0 when no threshold passes few enough unsafe samples.
    """
    p, y = np.asarray(p_safe, float).ravel(), np.asarray(y_true).ravel() > 0.5
    if not y.any() or y.all() or np.isnan(max_fpr):
        return float("nan")
    order = np.argsort(-p, kind="stable")
    p, y = p[order], y[order]
    last = np.r_[p[1:] != p[:-1], True]  # cut after each run of tied scores
    tp, fp = np.cumsum(y)[last], np.cumsum(~y)[last]
    ok = fp <= np.floor(min(max_fpr, 1.0) * (~y).sum() + 1e-3)
    f1 = 2 * tp / (tp + fp + y.sum())
    return float(f1[ok].max()) if ok.any() else 0.0


def log_loss(p_safe: np.ndarray, y_true: np.ndarray, eps: float = 1e-6) -> float:
    """Mean negative log-likelihood of the outcomes under P(safe) (clipped to [eps, 1-eps])."""
    p = np.clip(np.asarray(p_safe, float), eps, 1 - eps)
    y = np.asarray(y_true, float)
    return float(-np.mean(y * np.log(p) + (1 - y) * np.log(1 - p)))


def ece(p_safe: np.ndarray, y_true: np.ndarray, bins: int = 10, adaptive: bool = False
        ) -> float:
    """Expected calibration error of P(safe) with ``bins`` equal-width (``ECE``) or
    equal-count (``adaptive``) bins.

    This is the binary-event ECE: per bin |mean outcome - mean P(safe)|, weighted by size.
    """
    if not adaptive:
        return _one_column(ECE, p_safe, y_true, bins)
    p = np.asarray(p_safe, float)
    y = np.asarray(y_true, float)
    total = 0.0
    for g in np.array_split(np.argsort(p, kind="stable"), bins):
        if len(g):
            total += len(g) * abs(y[g].mean() - p[g].mean())
    return float(total / len(p)) if len(p) else float("nan")


def episode_resamples(n: int, groups: np.ndarray | None, rng, repeats: int = 50,
                      size: int | None = None) -> list[np.ndarray]:
    """Index sets of ``repeats`` bootstrap resamples of whole episodes (of single samples
    when ``groups`` is None), each of ``size`` episodes (default: as many as there are):
    episodes, not windows, are the independent draws."""
    if groups is None:
        groups = np.arange(n)
    units, inverse = np.unique(groups, return_inverse=True)
    order = np.argsort(inverse, kind="stable")
    members = np.split(order, np.cumsum(np.bincount(inverse, minlength=len(units)))[:-1])
    size = len(units) if size is None else size
    return [np.concatenate([members[u] for u in rng.integers(0, len(units), size)])
            for _ in range(repeats)]


def ece_change(raw: np.ndarray, calibrated: np.ndarray, y: np.ndarray,
               groups: np.ndarray | None, bins: int = 10, repeats: int = 200,
               seed: int = 0) -> dict[str, float]:
    """ECE of the raw and the calibrated scores, the change (calibrated - raw) and their
    standard errors over episode-bootstrap resamples (the change paired: both scores of the
    same resampled episodes), so that "calibration made ECE worse" can be told from noise.

    Returns ``ece_raw``, ``ece_calibrated``, ``ece_change`` and ``*_se`` of each (equal-width
    bins, as the test ECE). An equal-width ECE is a function of per-bin sums, so every
    resample is a weighted sum of per-episode bin sums: all resamples in one product.
    """
    raw, calibrated, y = (np.asarray(a, float) for a in (raw, calibrated, y))
    out = {"ece_raw": ece(raw, y, bins), "ece_calibrated": ece(calibrated, y, bins)}
    out["ece_change"] = out["ece_calibrated"] - out["ece_raw"]
    if len(y) == 0:
        return {**out, "ece_raw_se": np.nan, "ece_calibrated_se": np.nan,
                "ece_change_se": np.nan}
    units, inverse = np.unique(np.arange(len(y)) if groups is None else groups,
                               return_inverse=True)
    rng = np.random.default_rng(seed)
    # how often each episode is drawn in each resample: (repeats, episodes)
    weights = np.stack([np.bincount(rng.integers(0, len(units), len(units)),
                                    minlength=len(units)) for _ in range(repeats)])

    def resampled(p: np.ndarray) -> np.ndarray:
        b = np.clip((p * bins).astype(int), 0, bins - 1)
        cell = inverse * bins + b
        sums = [np.bincount(cell, v, len(units) * bins).reshape(len(units), bins)
                for v in (None, p - y)]
        count, gap = (weights @ m for m in sums)
        return np.abs(gap).sum(1) / np.maximum(count.sum(1), 1)

    r, c = resampled(raw), resampled(calibrated)
    out.update(ece_raw_se=float(r.std()), ece_calibrated_se=float(c.std()),
               ece_change_se=float((c - r).std()))
    return out


# ------------------------------------------------------------------ torchmetrics, per horizon


def _masked(probs, labels, known):
    k = torch.ones_like(labels, dtype=torch.bool) if known is None else known.bool()
    return probs.double(), labels > 0.5, k


class _Confusion(Metric):
    """Confusion counts (safe = 1 positive) per horizon over the known labels."""

    full_state_update = False

    def __init__(self, horizons: int, threshold: float = 0.5, **kwargs) -> None:
        super().__init__(**kwargs)
        self.threshold = threshold
        for name in ("tp", "fp", "fn", "tn"):
            self.add_state(name, torch.zeros(horizons, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, probs, labels, known=None) -> None:
        p, y, k = _masked(probs, labels, known)
        pred = p > self.threshold
        self.tp += (pred & y & k).sum(0)
        self.fp += (pred & ~y & k).sum(0)
        self.fn += (~pred & y & k).sum(0)
        self.tn += (~pred & ~y & k).sum(0)


class F1(_Confusion):
    """F1 of the safe class per horizon (0 without any positive), as ``f1_score``."""

    def compute(self):
        den = 2 * self.tp + self.fp + self.fn
        return torch.where(den > 0, 2 * self.tp / den.clamp_min(1), torch.zeros_like(den,
                                                                                 dtype=torch.double))


class FPR(_Confusion):
    """Unsafe windows passed as safe per horizon (nan without unsafe ones), as
    ``false_positive_rate``."""

    def compute(self):
        den = self.fp + self.tn
        return torch.where(den > 0, self.fp / den.clamp_min(1),
                           torch.full_like(den, float("nan"), dtype=torch.double))


class ECE(Metric):
    """Equal-width-bin ECE of P(safe) per horizon, as ``ece`` (bin sums, so it syncs)."""

    full_state_update = False

    def __init__(self, horizons: int, bins: int = 10, **kwargs) -> None:
        super().__init__(**kwargs)
        self.bins = bins
        for name in ("count", "sum_p", "sum_y"):
            self.add_state(name, torch.zeros(horizons, bins, dtype=torch.double),
                           dist_reduce_fx="sum")

    def update(self, probs, labels, known=None) -> None:
        p, y, k = _masked(probs, labels, known)
        horizons = p.shape[1]
        # one flat bin index per (sample, horizon): bin sums by bincount, no one-hot
        idx = (p * self.bins).long().clamp(0, self.bins - 1)
        flat = (idx + torch.arange(horizons, device=p.device) * self.bins).reshape(-1)
        w = k.double().reshape(-1)
        size = horizons * self.bins

        def sums(values):
            return torch.bincount(flat, weights=values.reshape(-1) * w,
                                  minlength=size).view(horizons, self.bins)

        self.count += sums(torch.ones_like(p))
        self.sum_p += sums(p)
        self.sum_y += sums(y.double())

    def compute(self):
        n = self.count.sum(1)
        return (self.sum_y - self.sum_p).abs().sum(1) / n.where(n > 0, float("nan"))


class Brier(Metric):
    """Brier score of P(safe) per horizon, as ``brier_score``."""

    full_state_update = False

    def __init__(self, horizons: int, **kwargs) -> None:
        super().__init__(**kwargs)
        self.add_state("sq", torch.zeros(horizons, dtype=torch.double), dist_reduce_fx="sum")
        self.add_state("n", torch.zeros(horizons, dtype=torch.double), dist_reduce_fx="sum")

    def update(self, probs, labels, known=None) -> None:
        p, y, k = _masked(probs, labels, known)
        self.sq += ((p - y.double()) ** 2 * k).sum(0)
        self.n += k.double().sum(0)

    def compute(self):
        return self.sq / self.n.where(self.n > 0, float("nan"))


def safety_metrics(horizons: int, threshold: float = 0.5, bins: int = 10):
    """F1, FPR, ECE and Brier per horizon as one torchmetrics ``MetricCollection`` (clone it
    per split; its states are sums, so DDP ranks sync exactly)."""
    return MetricCollection({"f1": F1(horizons, threshold), "fpr": FPR(horizons, threshold),
                             "ece": ECE(horizons, bins), "brier": Brier(horizons)},
                            compute_groups=False)
