"""netcal calibrators behind one adapter, and selection by held-out ECE.

netcal has known faults: MLE temperature/logistic scaling can return its input
unchanged, ENIR fails on separable scores and is slow on large sets (its cost grows with
N^2: 46 s on 20,000 samples here), and ``netcal.presentation`` may not import with a new
matplotlib (nothing here imports it). So each candidate is fitted inside a guard: one
that fails or returns its input unchanged is recorded and skipped, never fatal; ENIR is
fitted on a random subsample of at most ``enir_max`` samples (recorded in the result).
"""

from __future__ import annotations

import contextlib
import io
import warnings
from dataclasses import dataclass, field

import numpy as np

from safepred.calibration.metrics import brier_score, ece

CALIBRATORS = ("temperature", "logistic", "beta", "histogram", "isotonic", "enir", "bbq")
EPS = 1e-6


def _make(name: str):
    from netcal.binning import BBQ, ENIR, HistogramBinning, IsotonicRegression
    from netcal.scaling import BetaCalibration, LogisticCalibration, TemperatureScaling

    return {"temperature": TemperatureScaling, "logistic": LogisticCalibration,
            "beta": BetaCalibration, "histogram": HistogramBinning,
            "isotonic": IsotonicRegression, "enir": ENIR, "bbq": BBQ}[name]()


@dataclass
class Calibrator:
    """A fitted calibrator: raw P(safe) -> calibrated P(safe). ``identity`` when none won."""

    name: str
    model: object | None = None

    def __call__(self, p: np.ndarray) -> np.ndarray:
        p = np.clip(np.asarray(p, np.float64), EPS, 1 - EPS)
        if self.model is None:
            return p
        with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
            warnings.simplefilter("ignore")
            out = np.asarray(self.model.transform(p), np.float64)
        if out.ndim == 2:
            out = out[:, -1]
        return np.clip(out.reshape(-1), 0.0, 1.0)


@dataclass
class Selection:
    """The chosen calibrator and every candidate's held-out ECE and Brier (or why skipped)."""

    chosen: Calibrator
    candidates: dict[str, dict[str, float | str]] = field(default_factory=dict)


def _fit(name: str, p: np.ndarray, y: np.ndarray, enir_max: int, rng) -> Calibrator:
    if name == "enir" and len(p) > enir_max:
        keep = rng.choice(len(p), enir_max, replace=False)
        p, y = p[keep], y[keep]
    model = _make(name)
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()), \
            contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        model.fit(np.clip(p, EPS, 1 - EPS), y.astype(int))
    return Calibrator(name, model)


def select_calibrator(p_cal: np.ndarray, y_cal: np.ndarray, names=CALIBRATORS,
                      holdout: float = 0.3, bins: int = 10, enir_max: int = 4000,
                      seed: int = 0, groups: np.ndarray | None = None) -> Selection:
    """Fit each calibrator on part of the cal split, choose the lowest ECE on the rest,
    then refit the winner on the whole cal split. Test data never enter here.

    ``groups`` (the episode of each sample) makes the held-out part whole episodes, so a
    calibrator is never judged on windows of episodes it was fitted on.
    """
    p_cal = np.asarray(p_cal, float)
    y_cal = np.asarray(y_cal, float)
    rng = np.random.default_rng(seed)
    if groups is not None and len(np.unique(groups)) >= 2:
        eps = rng.permutation(np.unique(groups))
        n_hold = min(len(eps) - 1, max(1, round(len(eps) * holdout)))
        held = np.isin(groups, eps[:n_hold])
        fit_idx, hold_idx = np.flatnonzero(~held), np.flatnonzero(held)
    else:
        order = rng.permutation(len(p_cal))
        cut = int(len(order) * (1 - holdout))
        fit_idx, hold_idx = order[:cut], order[cut:]
    raw_hold = np.clip(p_cal[hold_idx], EPS, 1 - EPS)
    results: dict[str, dict[str, float | str]] = {
        "none": {"ece": ece(raw_hold, y_cal[hold_idx], bins),
                 "brier": brier_score(raw_hold, y_cal[hold_idx])}}
    for name in names:
        try:
            cal = _fit(name, p_cal[fit_idx], y_cal[fit_idx], enir_max, rng)
            out = cal(raw_hold)
            if not np.isfinite(out).all():
                raise ValueError("non-finite output")
            if np.allclose(out, raw_hold, atol=1e-6):
                results[name] = {"skipped": "returned its input unchanged"}
                continue
            results[name] = {"ece": ece(out, y_cal[hold_idx], bins),
                             "brier": brier_score(out, y_cal[hold_idx])}
            if name == "enir":
                results[name]["subsample"] = float(min(enir_max, len(fit_idx)))
        except Exception as exc:  # a failing calibrator is logged and skipped
            results[name] = {"skipped": f"{type(exc).__name__}: {exc}"[:200]}
    scored = {k: v["ece"] for k, v in results.items() if "ece" in v}
    best = min(scored, key=scored.get)
    chosen = Calibrator("none") if best == "none" else _fit(best, p_cal, y_cal, enir_max, rng)
    return Selection(chosen, results)
