"""Metrics with safe (1) as the positive class.

FPR = unsafe samples predicted safe / all unsafe samples: the dangerous error.
"""

from __future__ import annotations

import numpy as np


def confusion(y_true: np.ndarray, y_pred: np.ndarray) -> tuple[int, int, int, int]:
    """(tp, fp, fn, tn) with safe = 1 positive."""
    y_true = np.asarray(y_true).astype(bool)
    y_pred = np.asarray(y_pred).astype(bool)
    tp = int((y_true & y_pred).sum())
    fp = int((~y_true & y_pred).sum())
    fn = int((y_true & ~y_pred).sum())
    tn = int((~y_true & ~y_pred).sum())
    return tp, fp, fn, tn


def f1_score(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """F1 = 2TP / (2TP + FP + FN); 0 when there is no positive at all."""
    tp, fp, fn, _ = confusion(y_true, y_pred)
    return 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else 0.0


def false_positive_rate(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """FP / (FP + TN): the share of unsafe samples predicted safe (nan without unsafe ones)."""
    _, fp, _, tn = confusion(y_true, y_pred)
    return fp / (fp + tn) if fp + tn else float("nan")


def brier_score(p_safe: np.ndarray, y_true: np.ndarray) -> float:
    """Mean squared error between P(safe) and the outcome."""
    return float(np.mean((np.asarray(p_safe, float) - np.asarray(y_true, float)) ** 2))


def log_loss(p_safe: np.ndarray, y_true: np.ndarray, eps: float = 1e-6) -> float:
    """Mean negative log-likelihood of the outcomes under P(safe) (clipped to [eps, 1-eps])."""
    p = np.clip(np.asarray(p_safe, float), eps, 1 - eps)
    y = np.asarray(y_true, float)
    return float(-np.mean(y * np.log(p) + (1 - y) * np.log(1 - p)))


def ece(p_safe: np.ndarray, y_true: np.ndarray, bins: int = 10, adaptive: bool = False
        ) -> float:
    """Expected calibration error of P(safe) with ``bins`` equal-width (or equal-count) bins.

    This is the binary-event ECE: per bin |mean outcome - mean P(safe)|, weighted by size.
    """
    p = np.asarray(p_safe, float)
    y = np.asarray(y_true, float)
    if adaptive:
        order = np.argsort(p, kind="stable")
        groups = np.array_split(order, bins)
    else:
        idx = np.clip((p * bins).astype(int), 0, bins - 1)
        groups = [np.flatnonzero(idx == b) for b in range(bins)]
    total = 0.0
    for g in groups:
        if len(g):
            total += len(g) * abs(y[g].mean() - p[g].mean())
    return float(total / len(p)) if len(p) else float("nan")
