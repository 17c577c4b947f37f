"""netcal calibrators behind one adapter, and selection by held-out ECE.

netcal has known faults: MLE temperature/logistic scaling can return its input
unchanged, ENIR fails on separable scores and is slow on large sets (its cost grows with
N^2: 46 s on 20,000 samples here), and ``netcal.presentation`` may not import with a new
matplotlib (nothing here imports it). So each candidate is fitted inside a guard: one
that fails or returns its input unchanged is recorded and skipped, never fatal; ENIR is
fitted on a random subsample of at most ``enir_max`` samples (recorded in the result).

A user's own calibrator competes beside them, named by its class path
(``mypkg.calib.Shrink``, or ``{"class_path": ..., "init_args": {...}}`` as LightningCLI
names classes): any class with netcal's ``fit(scores, labels)`` and ``transform(scores)``.
It is fitted, guarded, scored and chosen exactly as the built-ins are.
"""

from __future__ import annotations

import contextlib
import io
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from safepred.errors import ConfigError
from safepred.imports import dotted

CALIBRATORS = ("temperature", "logistic", "beta", "histogram", "isotonic", "enir", "bbq")
EPS = 1e-6
#: grid points of a calibrator's lookup table (logit steps of about 0.007)
TABLE_POINTS = 4097


def horizon_columns(scores, labels, groups=None, known=None):
    """Per horizon j of (n, K) ``scores`` and ``labels``: (j, its known scores, their labels,
    their units or None), the rows a censored end left unknown dropped."""
    scores, labels = np.asarray(scores, float), np.asarray(labels, float)
    if scores.ndim != 2 or scores.shape != labels.shape:
        raise ValueError(f"scores and labels must be (n, K) arrays of one shape, got "
                         f"{scores.shape} and {labels.shape}")
    known = np.ones(scores.shape, bool) if known is None else np.asarray(known, bool)
    groups = None if groups is None else np.asarray(groups)
    for j in range(scores.shape[1]):
        ok = known[:, j]
        yield j, scores[ok, j], labels[ok, j], None if groups is None else groups[ok]


def calibrator_name(spec) -> str:
    """The name a calibrator is reported by: a built-in's, or its class path (with its
    init args, where it has any, so that two settings of one class stay apart)."""
    if not isinstance(spec, dict):
        return str(spec)
    args = spec.get("init_args") or {}
    inside = ",".join(f"{k}={v}" for k, v in sorted(args.items()))
    return f"{spec['class_path']}({inside})" if args else str(spec["class_path"])


def calibrator_class(spec) -> tuple[type, dict]:
    """The class and init args of a calibrator named by ``spec`` (a built-in's name, a
    dotted class path, or ``{"class_path": ..., "init_args": {...}}``).

    Raises:
        ValueError: an unknown name, a path that does not import, or a class without
            ``fit`` and ``transform``.
    """
    if isinstance(spec, dict):
        path, kwargs = spec.get("class_path"), dict(spec.get("init_args") or {})
    else:
        path, kwargs = spec, {}
    if path in CALIBRATORS:
        # netcal is imported only to fit: a loaded model's tables need none (the car has no netcal)
        from netcal.binning import BBQ, ENIR, HistogramBinning, IsotonicRegression
        from netcal.scaling import BetaCalibration, LogisticCalibration, TemperatureScaling

        return {"temperature": TemperatureScaling, "logistic": LogisticCalibration,
                "beta": BetaCalibration, "histogram": HistogramBinning,
                "isotonic": IsotonicRegression, "enir": ENIR, "bbq": BBQ}[path], kwargs
    if not isinstance(path, str) or "." not in path:
        raise ValueError(f"calibrator {path!r} is neither one of {list(CALIBRATORS)} nor a "
                         "class path (package.module.Class)")
    cls = dotted(path, "calibrator")  # its ConfigError is a ValueError
    if not (callable(getattr(cls, "fit", None)) and callable(getattr(cls, "transform", None))):
        raise ValueError(f"calibrator {path!r} has no fit(scores, labels) and "
                         "transform(scores) (netcal's interface)")
    return cls, kwargs


def _make(spec):
    cls, kwargs = calibrator_class(spec)
    return cls(**kwargs)


@dataclass
class Calibrator:
    """A fitted calibrator: raw P(safe) -> calibrated P(safe). ``identity`` when none won.

    A calibrator is a map of one number (monotone but for ENIR's and BBQ's averaged
    binnings), so ``as_table`` stores it as its values on a fine grid of the raw score's
    logit and applies it by interpolation: plain arrays to save (no pickled netcal
    object) and a vectorised lookup to run. The table equals the map to 1e-4 except
    within a grid step (0.007 in logit) of a binning calibrator's jumps, where its error
    is at most the jump (tested).
    """

    name: str
    model: object | None = None
    #: (logit grid, calibrated values) when stored as a lookup table
    table: tuple[np.ndarray, np.ndarray] | None = None

    def __call__(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, np.float64)
        if not np.isfinite(p).all():
            raise ValueError("calibrator input contains NaN or inf: a non-finite score is "
                             "never mapped to a chance")
        p = np.clip(p, EPS, 1 - EPS)
        if self.table is not None:
            z, values = self.table
            return np.interp(np.log(p / (1 - p)), z, values)
        if self.model is None:
            return p
        with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
            warnings.simplefilter("ignore")
            out = np.asarray(self.model.transform(p), np.float64)
        if out.ndim == 2:
            out = out[:, -1]
        return np.clip(out.reshape(-1), 0.0, 1.0)

    def as_table(self, points: int = TABLE_POINTS) -> Calibrator:
        """The same map as a lookup table on ``points`` logits spanning [EPS, 1 - EPS]."""
        if self.table is not None or self.model is None:
            return self
        edge = np.log((1 - EPS) / EPS)
        z = np.linspace(-edge, edge, points)
        return Calibrator(self.name, None, (z, self(1 / (1 + np.exp(-z)))))

    def state(self) -> dict:
        """Plain arrays and strings (what a weights-only file may hold)."""
        table = self.as_table().table
        return {"name": self.name, "z": None if table is None else np.asarray(table[0]),
                "values": None if table is None else np.asarray(table[1])}

    @classmethod
    def from_state(cls, state: dict) -> Calibrator:
        z, values = state.get("z"), state.get("values")
        if z is None:
            return cls(state["name"])
        return cls(state["name"], None, (np.asarray(z, np.float64),
                                         np.asarray(values, np.float64)))


@dataclass
class Selection:
    """The chosen calibrator and every candidate's held-out ECE and Brier (or why skipped)."""

    chosen: Calibrator
    candidates: dict[str, dict[str, float | str]] = field(default_factory=dict)


def _fit(spec, p: np.ndarray, y: np.ndarray, enir_max: int, rng) -> Calibrator:
    if spec == "enir" and len(p) > enir_max:
        keep = rng.choice(len(p), enir_max, replace=False)
        p, y = p[keep], y[keep]
    model = _make(spec)
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()), \
            contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        model.fit(np.clip(p, EPS, 1 - EPS), y.astype(int))
    return Calibrator(calibrator_name(spec), model)


CRITERIA = ("ece", "brier", "logloss")


#: the order in which candidates tied within noise are preferred: the low-variance parametric
#: maps first, then the raw scores, then the many-parameter maps. The raw scores are not the
#: free choice: they come from a class-weighted loss (each horizon balanced on train) and from
#: training episodes, so they carry a systematic offset on evaluation episodes that a cal
#: split of ~100 episodes cannot show beyond noise, while a two- or three-parameter map costs
#: almost no variance. Measured (README, "Calibration"): on 500 fresh Donkey episodes every
#: candidate beat the raw scores, by 0.006-0.020 ECE, at every horizon, including one where
#: the raw scores had tied on cal.
SIMPLICITY = ("logistic", "beta", "temperature", "none", "isotonic", "histogram", "bbq", "enir")


def _choose(results: dict, outputs: dict, y: np.ndarray, groups, bins: int, rng) -> str:
    """Lowest equal-count ECE among the candidates whose Brier score is not worse than the
    raw scores' beyond noise (a monotone map barely changes resolution, so a higher Brier
    means worse calibration, whatever a binned ECE says); ties within noise broken by
    Brier, Brier ties within noise by ``SIMPLICITY`` (a parametric map before the raw
    scores, the raw scores before a many-parameter map)."""
    # the metrics are torch's: imported to fit only, so a loaded model's tables need no torch
    from safepred.calibration.metrics import brier_score, ece, episode_resamples

    draws = episode_resamples(len(y), groups, rng)
    scored = []
    for k, v in results.items():
        if "ece" not in v:
            continue
        if k != "none":
            diff = [brier_score(outputs[k][i], y[i]) - brier_score(outputs["none"][i], y[i])
                    for i in draws]
            if v["brier"] - results["none"]["brier"] > np.std(diff):
                v["excluded"] = "Brier worse than the raw scores' beyond noise"
                continue
        scored.append(k)
    best = min(scored, key=lambda k: results[k]["ece"])
    se = float(np.std([ece(outputs[best][i], y[i], bins, adaptive=True) for i in draws]))
    results[best]["ece_se"] = se
    ties = [k for k in scored if results[k]["ece"] <= results[best]["ece"] + se]
    top = min(ties, key=lambda k: results[k]["brier"])
    close = []
    for k in ties:
        diff = [brier_score(outputs[k][i], y[i]) - brier_score(outputs[top][i], y[i])
                for i in draws]
        if results[k]["brier"] - results[top]["brier"] <= np.std(diff):
            close.append(k)
    rank = {k: i for i, k in enumerate(SIMPLICITY)}
    return min(close, key=lambda k: rank.get(k, len(rank)))


def select_calibrator(p_cal: np.ndarray, y_cal: np.ndarray, names=CALIBRATORS,
                      holdout: float = 0.3, bins: int = 10, enir_max: int = 4000,
                      seed: int = 0, groups: np.ndarray | None = None,
                      folds: int = 3, criterion: str = "ece") -> Selection:
    """Choose a calibrator on the cal split by its out-of-fold scores, then refit it on the
    whole cal split. Test data never enter here.

    With ``groups`` (the episode of each sample) the folds are whole episodes, so a
    calibrator is never judged on windows of episodes it was fitted on; every candidate's
    calibrated scores are pooled over the folds before they are scored. ``none`` (the raw
    scores) competes too. Without groups a single random ``holdout`` share is used.

    ``criterion="ece"`` (the default): among the candidates whose held-out Brier score is
    not worse than the raw scores' beyond one standard error, the lowest ECE, measured in
    equal-count bins of the held-out scores (equal-width bins are the very bins a
    histogram calibrator fits, so it would win by construction); the candidates within
    one standard error (over resampled episodes) of the best tie, then those within one
    standard error of the paired Brier difference of the lowest Brier among them, and the
    first of those in ``SIMPLICITY`` wins (logistic, beta, temperature, the raw scores, then
    the binning maps). ``brier`` and ``logloss`` choose by that
    proper score alone.
    """
    # the metrics are torch's: imported to fit only (as in ``_choose``)
    from safepred.calibration.metrics import brier_score, ece, log_loss

    if criterion not in CRITERIA:
        raise ValueError(f"calibration criterion must be one of {list(CRITERIA)}, got "
                         f"{criterion!r}")
    p_cal = np.asarray(p_cal, float)
    y_cal = np.asarray(y_cal, float)
    rng = np.random.default_rng(seed)
    if groups is not None and len(np.unique(groups)) >= 2:
        eps = rng.permutation(np.unique(groups))
        k = min(folds, len(eps))
        splits = [np.isin(groups, part) for part in np.array_split(eps, k)]
    else:
        held = np.zeros(len(p_cal), bool)
        held[rng.permutation(len(p_cal))[int(len(p_cal) * (1 - holdout)):]] = True
        splits = [held]
    evaluated = np.concatenate([np.flatnonzero(h) for h in splits])
    raw = np.clip(p_cal[evaluated], EPS, 1 - EPS)
    y_eval = y_cal[evaluated]
    g_eval = None if groups is None else np.asarray(groups)[evaluated]

    def scores(out: np.ndarray) -> dict[str, float]:
        return {"ece": ece(out, y_eval, bins, adaptive=True), "brier": brier_score(out, y_eval),
                "logloss": log_loss(out, y_eval, EPS)}

    outputs = {"none": raw}
    results: dict[str, dict[str, float | str]] = {"none": scores(raw)}
    specs = {calibrator_name(spec): spec for spec in names}
    for name, spec in specs.items():
        try:
            pooled = []
            for held in splits:
                cal = _fit(spec, p_cal[~held], y_cal[~held], enir_max, rng)
                pooled.append(cal(np.clip(p_cal[held], EPS, 1 - EPS)))
            out = np.concatenate(pooled)
            if not np.isfinite(out).all():
                raise ValueError("non-finite output")
            if np.allclose(out, raw, atol=1e-6):
                results[name] = {"skipped": "returned its input unchanged"}
                continue
            results[name] = scores(out)
            outputs[name] = out
            if name == "enir":
                results[name]["subsample"] = float(min(enir_max, len(p_cal)))
        except Exception as exc:  # a failing calibrator is logged and skipped
            results[name] = {"skipped": f"{type(exc).__name__}: {exc}"[:200]}
    if criterion == "ece":
        best = _choose(results, outputs, y_eval, g_eval, bins, rng)
    else:
        best = min((k for k, v in results.items() if "ece" in v),
                   key=lambda k: results[k][criterion])
    chosen = Calibrator("none") if best == "none" else \
        _fit(specs[best], p_cal, y_cal, enir_max, rng)
    return Selection(chosen, results)


@dataclass
class CalibrationConfig:
    """Calibrator selection settings (``--calibration.*``)."""

    #: candidates: built-in names, class paths of your own (netcal's fit / transform) or
    #: {class_path, init_args}
    names: list[str | dict[str, Any]] = field(default_factory=lambda: list(CALIBRATORS))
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
        for spec in self.names:
            if isinstance(spec, str) and spec in CALIBRATORS:
                continue  # netcal's own: not imported until fitted (the car has no netcal)
            try:
                cls, kwargs = calibrator_class(spec)
                cls(**kwargs)  # its init args, before any work
            except (ValueError, TypeError) as exc:
                raise ConfigError(f"calibration.names: {exc}; choose from "
                                  f"{list(CALIBRATORS)} or name a class of your own (the "
                                  "raw scores, 'none', always compete)") from None
        if not 0 < self.holdout < 1 or self.bins < 1 or self.folds < 2 or self.enir_max < 10:
            raise ConfigError("calibration: holdout must be in (0, 1), bins >= 1, folds >= 2, "
                              "enir_max >= 10")


class Calibration:
    """Per horizon, the calibrator with the lowest held-out ECE (``select_calibrator``);
    fitted on cal. Applied as lookup tables, so what is reported is what is deployed."""

    def __init__(self, config: CalibrationConfig | None = None) -> None:
        self.config = config or CalibrationConfig()
        self.selections: list[Selection] = []
        self.calibrators: list[Calibrator] = []

    @property
    def fitted(self) -> bool:
        return bool(self.calibrators)

    def fit(self, scores, labels, groups=None, known=None) -> Calibration:
        """Choose and fit one calibrator per horizon (column)."""
        c = self.config
        self.selections = [
            select_calibrator(p, y, tuple(c.names), c.holdout, c.bins, c.enir_max, c.seed, g,
                              c.folds, c.criterion)
            for _, p, y, g in horizon_columns(scores, labels, groups, known)]
        self.calibrators = [s.chosen.as_table() for s in self.selections]
        return self

    def __call__(self, scores: np.ndarray) -> np.ndarray:
        """Calibrated P(safe) of raw scores (n, K)."""
        if not self.fitted:
            raise RuntimeError("Calibration.fit has not run (PostProcessor.fit fits it on "
                               "the cal split before testing)")
        scores = np.asarray(scores, float)
        return np.stack([cal(scores[:, j]) for j, cal in enumerate(self.calibrators)], 1)
