"""The pipeline's post-processors: what turns a label predictor's scores into calibrated
chances with a bound. Each has ``fit(scores, labels, groups, known)``: scores and labels
are (n, K) arrays (one column per horizon), ``groups`` the independent unit (episode or
block) of each row, ``known`` which labels a censored end left known. Both are saved with
the registered model (``SafetyMonitor``); the callbacks only call ``fit`` at their moment.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from safepred.calibration.calibrators import (
    CALIBRATORS,
    CRITERIA,
    Calibrator,
    Selection,
    select_calibrator,
)
from safepred.calibration.conformal import ConformalBounds, check_settings, concali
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
    #: bins; None: the valid method takes the count in ``q_candidates`` whose bounds are
    #: tightest on the cal split (val is never used to choose), the paper's method 10
    q: int | None = None
    q_candidates: list[int] = field(default_factory=lambda: [2, 3, 5, 8, 10, 15, 20])
    #: the fewest bins whose mean bound on cal is within this share of the tightest win:
    #: M resamples give each bound a Monte-Carlo noise of several per cent, and more bins
    #: mean fewer episodes per bin (a noisier choice, wider widest bins)
    q_tolerance: float = 0.1
    m: int = 200
    n: int = 1000
    methods: list[str] = field(default_factory=lambda: ["valid", "paper"])
    bins: int = 10
    seed: int = 0
    #: random halvings of the val + test episodes for the re-split coverage (0: off)
    resplits: int = 20

    def __post_init__(self) -> None:
        try:
            check_settings(self.alpha, 10 if self.q is None else self.q, self.m, self.n,
                           self.methods)
            if not self.q_candidates or any(int(c) != c or c < 1 for c in self.q_candidates):
                raise ValueError(f"conformal q_candidates must be integers >= 1, got "
                                 f"{self.q_candidates}")
        except ValueError as exc:
            raise ConfigError(f"{exc} (--conformal.*)") from None
        if self.bins < 1 or self.resplits < 0 or self.q_tolerance < 0:
            raise ConfigError("conformal.bins must be >= 1, conformal.resplits >= 0 and "
                              "conformal.q_tolerance >= 0")


def _columns(scores, labels, groups, known):
    scores, labels = np.asarray(scores, float), np.asarray(labels, float)
    if scores.ndim != 2 or scores.shape != labels.shape:
        raise ValueError(f"scores and labels must be (n, K) arrays of one shape, got "
                         f"{scores.shape} and {labels.shape}")
    known = np.ones(scores.shape, bool) if known is None else np.asarray(known, bool)
    groups = None if groups is None else np.asarray(groups)
    for j in range(scores.shape[1]):
        ok = known[:, j]
        yield j, scores[ok, j], labels[ok, j], None if groups is None else groups[ok]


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
            for _, p, y, g in _columns(scores, labels, groups, known)]
        self.calibrators = [s.chosen.as_table() for s in self.selections]
        return self

    def __call__(self, scores: np.ndarray) -> np.ndarray:
        """Calibrated P(safe) of raw scores (n, K)."""
        if not self.fitted:
            raise RuntimeError("Calibration.fit has not run (CalibrationCallback fits it on "
                               "the cal split before testing)")
        scores = np.asarray(scores, float)
        return np.stack([cal(scores[:, j]) for j, cal in enumerate(self.calibrators)], 1)


class Conformal:
    """Conformal bounds of calibrated P(safe) per horizon and method; fitted on val only,
    after the calibration (the bounds are of the calibrated scores). With ``q: null`` the
    valid method's bin count is chosen first on another split (``choose_bins``, cal)."""

    def __init__(self, config: ConformalConfig | None = None) -> None:
        self.config = config or ConformalConfig()
        self.bounds: dict[str, list[ConformalBounds]] = {}
        #: the valid method's bins per horizon, once chosen (``choose_bins``)
        self.chosen_q: list[int] = []

    @property
    def fitted(self) -> bool:
        return bool(self.bounds)

    @property
    def deployed(self) -> list[ConformalBounds]:
        """The bounds the monitor serves: ``valid`` when fitted, else the first method's."""
        return self.bounds.get("valid") or next(iter(self.bounds.values()))

    def q_for(self, method: str, j: int) -> int:
        """The bin count of ``method`` at horizon column ``j``."""
        if self.config.q is not None:
            return self.config.q
        if method == "valid" and self.chosen_q:
            return self.chosen_q[j]
        return 10

    def choose_bins(self, scores, labels, groups=None, known=None) -> list[int]:
        """Per horizon, the fewest candidate bins whose valid mean bound on these
        (calibrated, cal-split) scores is within ``q_tolerance`` of the tightest; a count
        must leave each bin two samples."""
        c = self.config
        self.chosen_q = []
        for j, g, y, grp in _columns(scores, labels, groups, known):
            widths = {}
            for q in sorted(set(c.q_candidates)):
                if len(g) >= 2 * q:
                    widths[q] = concali(g, y, c.alpha, q, c.m, c.n, "valid", c.seed + j,
                                        grp).mean_bound
            best = min(widths.values()) if widths else 0.0
            self.chosen_q.append(min((q for q, w in widths.items()
                                      if w <= best * (1 + c.q_tolerance)), default=1))
        return self.chosen_q

    def fit(self, scores, labels, groups=None, known=None) -> Conformal:
        """Fit every configured method per horizon on calibrated ``scores``."""
        c = self.config
        self.bounds = {method: [] for method in c.methods}
        for j, g, y, grp in _columns(scores, labels, groups, known):
            for method in c.methods:
                q = max(1, min(self.q_for(method, j), len(g) // 2))
                self.bounds[method].append(concali(g, y, c.alpha, q, c.m, c.n, method,
                                                   c.seed + j, grp))
        return self


@dataclass
class MonitorConfig:
    """What the registered monitor does besides its chances (``--monitor.*``): when it
    raises an alarm, and the false-alarm rate of its shift signal.

    ``max_fpr``: the share of unsafe windows that may pass without an alarm; the threshold
    is chosen on cal so that fresh unsafe windows pass at most that often (a conformal
    quantile of the unsafe cal windows' scores). None: alarm iff P(safe) <= the task's
    threshold (0.5). ``on``: the score compared, calibrated ``p_safe`` or the interval's
    ``lower`` end (more alarms for the same target when the bound is wide).
    """

    max_fpr: float | None = None
    on: str = "p_safe"
    #: the shift score's threshold: this quantile of the cal frames' scores
    shift_quantile: float = 0.99

    def __post_init__(self) -> None:
        if self.max_fpr is not None and not 0 < self.max_fpr < 1:
            raise ConfigError(f"monitor.max_fpr must be in (0, 1) or null, got {self.max_fpr}")
        if self.on not in ("p_safe", "lower"):
            raise ConfigError(f"monitor.on must be p_safe or lower, got {self.on!r}")
        if not 0 < self.shift_quantile < 1:
            raise ConfigError("monitor.shift_quantile must be in (0, 1)")


class Alarm:
    """Per-horizon alarm thresholds: an alarm when the score is at or below its threshold."""

    def __init__(self, config: MonitorConfig | None = None, default: float = 0.5) -> None:
        self.config = config or MonitorConfig()
        self.thresholds: list[float] = []
        self.default = default

    @property
    def fitted(self) -> bool:
        return bool(self.thresholds)

    def fit(self, scores, labels, groups=None, known=None) -> Alarm:
        """Thresholds from the unsafe windows' scores (``on``: calibrated P(safe) or the
        lower ends) of a held-out split (the fit uses cal; val stays with the bounds):
        with n unsafe windows the threshold is their ceil((n+1)(1-max_fpr))-th smallest
        score, so a fresh unsafe window scores above it with probability <= max_fpr."""
        beta = self.config.max_fpr
        self.thresholds = []
        for _, g, y, _ in _columns(scores, labels, groups, known):
            unsafe = np.sort(g[y < 0.5])
            if beta is None:
                self.thresholds.append(self.default)
                continue
            rank = int(np.ceil((len(unsafe) + 1) * (1 - beta)))
            self.thresholds.append(float(unsafe[rank - 1]) if rank <= len(unsafe) else 1.0)
        return self

    def __call__(self, scores: np.ndarray) -> np.ndarray:
        """Alarms (n, K) of scores (n, K)."""
        t = np.asarray(self.thresholds if self.fitted else [self.default] * scores.shape[1])
        return np.asarray(scores, float) <= t[None]
