"""Intervals that stay true as the world drifts: adaptive conformal inference on the
monitor's own delayed outcomes.

A prediction made at step i for horizon k is resolved at step i + k, when the robot knows
whether it was safe. Per horizon and per bin of the calibrated score, ``OnlineBounds``
keeps the last ``recent`` resolved predictions and tracks the bound as adaptive conformal
inference does (Gibbs and Candes 2021, in its quantile-tracking form):
``c <- max(0, c + gamma * (err - alpha))``, where ``err`` says whether the bin's recent gap
|mean outcome - mean P(safe)| lies outside ``c``. For any sequence of outcomes, shifted or
not, the long-run fraction of resolved steps whose gap lies outside the bound tends to
alpha. The state lives for a deployment (``reset``), not an episode.

``OnlineRecalibration`` (``recalibrate: true``) moves the chance itself: per horizon a
Platt map p' = sigmoid(a logit(p) + b) of the fitted calibrated chance p, started at the
identity (a, b) = (1, 0) and moved by one gradient step of the log loss per resolved
prediction, with a pull of strength ``prior`` back to the identity (so that without
drift it stays where the fit left it). The intervals are then the adaptive ones around
p' (binned by p'): the adaptive conformal guarantee holds for any sequence of scores, so
it holds for the recalibrated ones too; the fitted static bounds do not (they were fitted
for p, not p'), and the alarm thresholds, fitted for p, become a rule on p' without the
``max_fpr`` guarantee.

``OnlineAlarm`` (``alarm: true``) tracks the alarm thresholds themselves, so that unsafe
windows pass without an alarm at the rate ``alarm_fpr``, whatever the chances do: per
horizon the threshold's logit moves by ``alarm_gamma * (passed - alarm_fpr)`` each time a
window resolves unsafe (up when it passed, down when the alarm caught it), and safe
outcomes leave it alone. Under a shift that pushes every chance towards "unsafe", the
fitted threshold alarms on almost every window and lets far fewer unsafe ones pass than
the budget allows; the tracked one comes down until the budget is spent, and the monitor
stops crying wolf. The guarantee is that of adaptive conformal inference, for any
sequence of windows: the logit rises only when a window that passed resolves, a window
passes only while the logit is below L (the logit of the clipped scores' top), and at
most k predictions of horizon k wait for their outcome at once, so the logit never
exceeds L + (k + 1) gamma, and over T resolved unsafe windows the share that passed is at
most ``alarm_fpr + (L + (k + 1) gamma - theta_0) / (gamma T)``
(``OnlineAlarm.pass_bound``). It is a long-run rate over the deployment, not a per-window
probability, and it counts the threshold's own alarms: the alarms a shifted or
out-of-domain window gets anyway only lower the served rate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safepred.calibration.conformal import ConformalBounds
from safepred.errors import ConfigError


@dataclass
class OnlineConfig:
    """Online interval settings (``--online.*`` of ``safepred replay``)."""

    enabled: bool = False
    #: step of the bound per resolved prediction (in probability units)
    gamma: float = 0.02
    #: resolved predictions per bin that make its recent gap
    recent: int = 200
    #: resolved predictions a bin needs before its bound adapts
    min_count: int = 30
    #: recalibrate the chance online (``OnlineRecalibration``), not only the interval
    recalibrate: bool = False
    #: its gradient step per resolved prediction
    lr: float = 0.02
    #: its pull back to the fitted calibration per step (a share of the distance; it
    #: biases a drifted map by about prior / lr of its distance from the identity)
    prior: float = 0.0001
    #: track the alarm thresholds online (``OnlineAlarm``)
    alarm: bool = False
    #: the share of unsafe windows that may pass without an alarm, in the long run
    alarm_fpr: float = 0.05
    #: the threshold's step in logit units per resolved unsafe window
    alarm_gamma: float = 0.02

    def __post_init__(self) -> None:
        if self.gamma <= 0 or self.recent < 2 or not 1 <= self.min_count <= self.recent:
            raise ConfigError("monitor.online: gamma must be > 0, recent >= 2 and "
                              "1 <= min_count <= recent")
        if self.lr <= 0 or not 0 <= self.prior < 1:
            raise ConfigError("monitor.online: lr must be > 0 and prior in [0, 1)")
        if not 0 < self.alarm_fpr < 1 or self.alarm_gamma <= 0:
            raise ConfigError("monitor.online: alarm_fpr must be in (0, 1) and alarm_gamma "
                              "> 0")


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, float), 1e-3, 1 - 1e-3)
    return np.log(p) - np.log1p(-p)


class OnlineRecalibration:
    """Per horizon, a Platt map of the calibrated chance tracked online (module doc)."""

    def __init__(self, horizons: int, config: OnlineConfig | None = None) -> None:
        self.config = config or OnlineConfig(enabled=True, recalibrate=True)
        self.horizons = horizons
        self.reset()

    def reset(self) -> None:
        """Back to the fitted calibration (the identity map)."""
        self.a = np.ones(self.horizons)
        self.b = np.zeros(self.horizons)
        self.updates = np.zeros(self.horizons, int)

    def __call__(self, p: np.ndarray) -> np.ndarray:
        """Recalibrated chances of calibrated ones (n, K)."""
        z = _logit(p) * self.a[None] + self.b[None]
        return 1.0 / (1.0 + np.exp(-z))

    def update(self, j: int, p: float, outcome: float) -> None:
        """One resolved prediction of horizon column ``j``: its calibrated chance ``p``
        (before this map) and its ``outcome`` (1 safe)."""
        x = float(_logit(p))
        q = 1.0 / (1.0 + np.exp(-(self.a[j] * x + self.b[j])))
        c = self.config
        self.a[j] -= c.lr * (q - outcome) * x + c.prior * (self.a[j] - 1.0)
        self.b[j] -= c.lr * (q - outcome) + c.prior * self.b[j]
        self.updates[j] += 1


#: the clipped scores' logit range: scores are compared as logit(clip(p, 1e-3, 1 - 1e-3))
LOGIT_END = float(np.log(999.0))


class OnlineAlarm:
    """Per horizon, an alarm threshold tracked on delayed outcomes so that unsafe windows
    pass at the long-run rate ``alarm_fpr`` (module doc).

    Args:
        thresholds: the fitted thresholds (K,): an alarm when the score is at or below.
        horizons: the horizons (K,) in steps: the most predictions waiting at once.
        config: ``alarm_fpr`` and ``alarm_gamma``.
    """

    def __init__(self, thresholds, horizons, config: OnlineConfig | None = None) -> None:
        self.config = config or OnlineConfig(enabled=True, alarm=True)
        self.fitted = np.asarray(thresholds, float).reshape(-1)
        self.horizons = np.asarray(horizons, int).reshape(-1)
        if len(self.horizons) != len(self.fitted):
            raise ValueError(f"{len(self.fitted)} thresholds for {len(self.horizons)} "
                             "horizons")
        self.reset()

    def reset(self) -> None:
        """Back to the fitted thresholds, no outcome seen (a new deployment)."""
        self.theta = _logit(self.fitted)
        self.unsafe = np.zeros(len(self.fitted), int)
        self.passed = np.zeros(len(self.fitted), int)

    @property
    def thresholds(self) -> np.ndarray:
        """The current thresholds (K,) in probability."""
        return 1.0 / (1.0 + np.exp(-self.theta))

    def __call__(self, scores: np.ndarray) -> np.ndarray:
        """Alarms (n, K) of scores (n, K): the clipped score's logit at or below the
        tracked one."""
        return _logit(scores) <= self.theta[None]

    def update(self, j: int, passed: bool) -> None:
        """One window of horizon column ``j`` resolved unsafe: whether it ``passed``
        without the threshold's alarm when it was scored."""
        c = self.config
        self.theta[j] += c.alarm_gamma * (float(passed) - c.alarm_fpr)
        self.unsafe[j] += 1
        self.passed[j] += int(passed)

    def pass_rate(self) -> np.ndarray:
        """The share (K,) of resolved unsafe windows that passed (nan before any)."""
        with np.errstate(invalid="ignore"):
            return self.passed / np.where(self.unsafe > 0, self.unsafe, np.nan)

    def pass_bound(self) -> np.ndarray:
        """The guarantee (K,) on ``pass_rate`` after the windows seen so far (module doc):
        ``alarm_fpr`` plus the tracked logit's largest possible rise over gamma T."""
        c = self.config
        top = LOGIT_END + (self.horizons + 1) * c.alarm_gamma
        with np.errstate(divide="ignore", invalid="ignore"):
            return c.alarm_fpr + (top - _logit(self.fitted)) / (
                c.alarm_gamma * np.where(self.unsafe > 0, self.unsafe, np.nan))


class _Recent:
    """The last ``size`` (score, outcome) pairs of one bin, with running sums (O(1))."""

    __slots__ = ("g", "y", "n", "i", "sum_g", "sum_y")

    def __init__(self, size: int) -> None:
        self.g, self.y = np.zeros(size), np.zeros(size)
        self.n = self.i = 0
        self.sum_g = self.sum_y = 0.0

    def push(self, g: float, y: float) -> None:
        if self.n == len(self.g):
            self.sum_g -= self.g[self.i]
            self.sum_y -= self.y[self.i]
        else:
            self.n += 1
        self.g[self.i], self.y[self.i] = g, y
        self.sum_g += g
        self.sum_y += y
        self.i = (self.i + 1) % len(self.g)

    def gap(self) -> float:
        return abs(self.sum_y - self.sum_g) / self.n


class OnlineBounds:
    """Per-horizon, per-bin bounds adapted from delayed outcomes (see the module doc)."""

    def __init__(self, bounds: list[ConformalBounds], alpha: float | None = None,
                 config: OnlineConfig | None = None) -> None:
        self.static = bounds
        self.config = config or OnlineConfig(enabled=True)
        self.alpha = bounds[0].alpha if alpha is None else alpha
        self.reset()

    def reset(self) -> None:
        """Start a new deployment: bounds back to the fitted ones, no outcomes seen."""
        r = self.config.recent
        self.c = [np.array(b.bounds, float) for b in self.static]
        self.history = [[_Recent(r) for _ in b.bounds] for b in self.static]
        self.resolved = [np.zeros(len(b.bounds), int) for b in self.static]
        self.misses = [np.zeros(len(b.bounds), int) for b in self.static]

    def interval(self, j: int, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[g - c_t, g + c_t] with the current bounds of horizon column ``j``."""
        g = np.asarray(g, float)
        c = self.c[j][self.static[j].bin_of(g)]
        return np.clip(g - c, 0, 1), np.clip(g + c, 0, 1)

    def gap(self, j: int, b: int) -> float:
        """The bin's recent |mean outcome - mean P(safe)| (nan before ``min_count``)."""
        h = self.history[j][b]
        return h.gap() if h.n >= self.config.min_count else float("nan")

    def update(self, j: int, g: float, outcome: float) -> bool | None:
        """Resolve one prediction ``g`` of horizon column ``j`` with its ``outcome`` (1
        safe); returns whether its bin's recent gap lay inside the bound (None: too few)."""
        edges = self.static[j].edges
        b = min(max(int(np.searchsorted(edges, g, side="right")) - 1, 0), len(edges) - 2)
        h = self.history[j][b]
        h.push(float(g), float(outcome))
        if h.n < self.config.min_count:
            return None
        err = h.gap() > self.c[j][b]
        self.resolved[j][b] += 1
        self.misses[j][b] += int(err)
        self.c[j][b] = max(0.0, self.c[j][b] + self.config.gamma * (float(err) - self.alpha))
        return not err


def static_coverage(bounds: ConformalBounds, g: np.ndarray, outcome: np.ndarray,
                    recent: int = 200, min_count: int = 30) -> np.ndarray:
    """The same statistic for fixed bounds: per bin, the fraction of resolved steps whose
    recent gap lies inside the bound (nan where a bin never has ``min_count``)."""
    q = len(bounds.bounds)
    hist = [_Recent(recent) for _ in range(q)]
    inside, total = np.zeros(q), np.zeros(q)
    for gi, yi, b in zip(np.asarray(g, float), np.asarray(outcome, float),
                         bounds.bin_of(np.asarray(g, float)), strict=True):
        hist[b].push(gi, yi)
        if hist[b].n >= min_count:
            inside[b] += hist[b].gap() <= bounds.bounds[b]
            total[b] += 1
    with np.errstate(invalid="ignore"):
        return inside / np.where(total > 0, total, np.nan)
