"""The alarm of the post-processor: the ``monitor`` section's settings (``MonitorConfig``)
and the per-horizon thresholds they choose on cal (``Alarm``): the task's threshold, a
per-window miss rate (``max_fpr``) or a share of good runs interrupted
(``interrupted_runs``), with what a shifted window's alarm compares."""

from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass

import numpy as np

from safepred.calibration.calibrators import horizon_columns
from safepred.errors import ConfigError


@dataclass(frozen=True)
class MonitorConfig:
    """What the registered monitor does besides its chances (``--monitor.*``): when it
    raises an alarm, and the false-alarm rate of its shift signal.

    ``max_fpr``: the share of unsafe windows that may pass without an alarm; the threshold
    is chosen on cal so that fresh unsafe windows pass at most that often (a conformal
    quantile of the unsafe cal windows' scores). ``interrupted_runs`` instead: the share of
    incident-free drives that may see any alarm; one threshold for every horizon, chosen
    on cal's incident-free episodes (those with no unsafe label) by split conformal over
    episodes: with n of them, their lowest scores' floor(a (n + 1))-th smallest bounds the
    alarm from below, so a fresh incident-free drive exchangeable with them sees an alarm
    with probability at most a (marginally over the draw of cal). With
    ``interrupted_confidence`` c as well, the guarantee holds per draw: the rank is the
    largest r with P(Binomial(n, a) < r) <= 1 - c, so that with probability at least c
    over the draw of cal the share of fresh incident-free drives interrupted is at most a
    (training-conditional; a lower threshold, fewer alarms warned). Neither: alarm iff
    P(safe) <= the task's threshold (0.5). ``on``: the score compared, calibrated
    ``p_safe`` or the interval's ``lower`` end (more alarms for the same target when the
    bound is wide).
    ``when_shifted``: what a window whose last frame the shift score flags gets: ``keep``
    (the usual alarm), ``alarm`` (always an alarm: the model is lost) or ``lower`` (the
    alarm compares the interval's lower end, never the chance itself). ``adapt``: the
    monitor's test-time adaptation of its encoder's normalisation statistics in the loop
    (``adaptation.norm``): ``off``, ``always`` (every frame) or ``shifted`` (the frames the
    shift score flags, until it no longer does), ``adapt_momentum`` per batch of 8 frames;
    ``adapt_reset``: when the adapted statistics go back to the fitted ones, at a new
    ``deployment`` only or at every new ``episode`` too (each drive adapts afresh).
    ``memo``: MEMO on the head in the loop (``adaptation.memo.WindowMEMO``), with the same
    choices, ``memo_views`` augmented copies of each window and step size ``memo_lr``.
    ``debounce`` [n, m]: over a drive (``step``, a whole drive's windows) each horizon's
    alarm is raised once n of its last m steps are at or below the threshold, and, once
    raised, cleared after ``clear_after`` steps in a row that are not (``Debounce``); a
    step outside the valid domain is an alarm at once. None: every step on its own. With
    ``interrupted_runs`` the threshold is chosen for the debounced alarm, so the guarantee
    holds for the alarm as served. Windows without a drive around them (a batch) are
    answered one by one (more alarms, never fewer raised by a lone low step).
    ``alarm_horizons``: the horizons whose alarm is served (None: all); the others' alarm
    column stays off (their chances and intervals are still served), and with
    ``interrupted_runs`` the one threshold is chosen on the served horizons alone.
    """

    max_fpr: float | None = None
    interrupted_runs: float | None = None
    interrupted_confidence: float | None = None
    on: str = "p_safe"
    #: the shift score's threshold: this quantile of the cal frames' scores
    shift_quantile: float = 0.99
    when_shifted: str = "keep"
    adapt: str = "off"
    adapt_momentum: float = 0.1
    adapt_reset: str = "deployment"
    memo: str = "off"
    memo_views: int = 8
    memo_lr: float = 5e-3
    debounce: list[int] | None = None
    clear_after: int = 1
    alarm_horizons: list[int] | None = None
    mount: str = "detect"

    def __post_init__(self) -> None:
        if self.debounce is not None and (
                len(self.debounce) != 2 or any(int(v) != v for v in self.debounce)
                or not 1 <= self.debounce[0] <= self.debounce[1]):
            raise ConfigError(f"monitor.debounce must be [n, m] with 1 <= n <= m (raise after n "
                              f"of the last m steps) or null, got {self.debounce}")
        if self.alarm_horizons is not None and (
                not self.alarm_horizons or any(int(k) != k or k < 1 for k in self.alarm_horizons)):
            raise ConfigError(f"monitor.alarm_horizons must be a non-empty list of the model's "
                              f"horizons or null, got {self.alarm_horizons}")
        if int(self.clear_after) != self.clear_after or self.clear_after < 1:
            raise ConfigError(f"monitor.clear_after must be an integer >= 1, got "
                              f"{self.clear_after}")
        if self.max_fpr is not None and not 0 < self.max_fpr < 1:
            raise ConfigError(f"monitor.max_fpr must be in (0, 1) or null, got {self.max_fpr}")
        if self.interrupted_runs is not None and not 0 < self.interrupted_runs < 1:
            raise ConfigError(f"monitor.interrupted_runs must be in (0, 1) or null, got "
                              f"{self.interrupted_runs}")
        if self.interrupted_confidence is not None and (
                self.interrupted_runs is None or not 0 < self.interrupted_confidence < 1):
            raise ConfigError(f"monitor.interrupted_confidence must be in (0, 1) and needs "
                              f"monitor.interrupted_runs, got {self.interrupted_confidence} "
                              f"with interrupted_runs {self.interrupted_runs}")
        if self.interrupted_runs is not None and self.max_fpr is not None:
            raise ConfigError("monitor.max_fpr and monitor.interrupted_runs each choose the "
                              "alarm's thresholds: set one of them (the other null)")
        if self.on not in ("p_safe", "lower"):
            raise ConfigError(f"monitor.on must be p_safe or lower, got {self.on!r}")
        if not 0 < self.shift_quantile < 1:
            raise ConfigError("monitor.shift_quantile must be in (0, 1)")
        if self.when_shifted not in WHEN_SHIFTED:
            raise ConfigError(f"monitor.when_shifted must be one of {list(WHEN_SHIFTED)}, got "
                              f"{self.when_shifted!r}")
        if self.adapt not in ADAPT:
            raise ConfigError(f"monitor.adapt must be one of {list(ADAPT)}, got {self.adapt!r}")
        if not 0 < self.adapt_momentum <= 1:
            raise ConfigError("monitor.adapt_momentum must be in (0, 1]")
        if self.adapt_reset not in ADAPT_RESET:
            raise ConfigError(f"monitor.adapt_reset must be one of {list(ADAPT_RESET)}, got "
                              f"{self.adapt_reset!r}")
        if self.mount not in MOUNT:
            raise ConfigError(f"monitor.mount must be one of {list(MOUNT)}, got {self.mount!r}")
        if self.memo not in ADAPT:
            raise ConfigError(f"monitor.memo must be one of {list(ADAPT)}, got {self.memo!r}")
        if int(self.memo_views) != self.memo_views or self.memo_views < 2:
            raise ConfigError(f"monitor.memo_views must be an integer >= 2, got "
                              f"{self.memo_views}")
        if not self.memo_lr > 0:
            raise ConfigError(f"monitor.memo_lr must be > 0, got {self.memo_lr}")


#: what a shifted window's alarm compares (``MonitorConfig.when_shifted``)
WHEN_SHIFTED = ("keep", "alarm", "lower")


#: when the monitor adapts its encoder's normalisation (``MonitorConfig.adapt``)
ADAPT = ("off", "always", "shifted")
MOUNT = ("off", "detect", "adapt")


#: when the adapted normalisation goes back to the fitted one (``MonitorConfig.adapt_reset``)
ADAPT_RESET = ("deployment", "episode")


class Alarm:
    """Per-horizon alarm thresholds: an alarm when the score is at or below its threshold."""

    def __init__(self, config: MonitorConfig | None = None, default: float = 0.5) -> None:
        self.config = config or MonitorConfig()
        self.thresholds: list[float] = []
        self.default = default
        #: which horizon columns serve an alarm (None: all), from ``alarm_horizons``
        self.served: list[bool] | None = None

    @property
    def fitted(self) -> bool:
        return bool(self.thresholds)

    def serving(self, horizons: list[int] | None) -> None:
        """Set the served columns (``served``) for the model's ``horizons`` from
        ``alarm_horizons`` (None: every column serves)."""
        chosen, self.served = self.config.alarm_horizons, None
        if chosen is None:
            return
        missing = sorted(set(chosen) - set(horizons or []))
        if horizons is None or missing:
            raise ConfigError(f"monitor.alarm_horizons {missing or chosen} are not horizons of "
                              f"the model {list(horizons or [])}")
        self.served = [k in chosen for k in horizons]

    def fit(self, scores, labels, groups=None, known=None, ends=None,
            horizons: list[int] | None = None) -> Alarm:
        """Thresholds from the unsafe windows' scores (``on``: calibrated P(safe) or the
        lower ends) of a held-out split (the fit uses cal; val stays with the bounds):
        with n unsafe windows the threshold is their ceil((n+1)(1-max_fpr))-th smallest
        score, so a fresh unsafe window scores above it with probability <= max_fpr."""
        self.serving(horizons)
        if self.config.interrupted_runs is not None:
            return self._fit_runs(scores, labels, groups, known, ends)
        beta = self.config.max_fpr
        self.thresholds = []
        for _, g, y, _ in horizon_columns(scores, labels, groups, known):
            unsafe = np.sort(g[y < 0.5])
            if beta is None:
                self.thresholds.append(self.default)
                continue
            rank = int(np.ceil((len(unsafe) + 1) * (1 - beta)))
            self.thresholds.append(float(unsafe[rank - 1]) if rank <= len(unsafe) else 1.0)
        return self

    def _fit_runs(self, scores, labels, groups, known, ends=None) -> Alarm:
        """One threshold for every horizon from cal's incident-free episodes (``groups``,
        the independent units, none of whose known labels is unsafe): each scores the
        highest threshold at which its alarm would ring anywhere (its lowest score over
        windows and horizons; with ``debounce`` [n, m] the lowest n-th smallest score of m
        consecutive steps, the windows ordered by their ``ends``), and the alarm rings
        below the floor(a (n + 1))-th smallest of those n scores
        (``MonitorConfig.interrupted_runs`` = a). Too few such episodes for a: the default
        threshold, with a warning (more alarms, never fewer)."""
        a = self.config.interrupted_runs
        scores, labels = np.asarray(scores, float), np.asarray(labels, float)
        known = np.ones(scores.shape, bool) if known is None else np.asarray(known, bool)
        if groups is None:
            raise ConfigError("monitor.interrupted_runs needs the cal windows' episodes")
        groups = np.asarray(groups)
        cols = slice(None) if self.served is None else np.flatnonzero(self.served)
        lowest = []
        for e in np.unique(groups):
            rows = groups == e
            if (labels[rows] < 0.5)[known[rows]].any():
                continue  # an incident (or its approach) in this episode
            order = np.flatnonzero(rows)
            if ends is not None:
                order = order[np.argsort(np.asarray(ends)[order], kind="stable")]
            lowest.append(ringing_score(scores[order][:, cols], self.config.debounce))
        j = run_rank(len(lowest), a, self.config.interrupted_confidence)
        k = scores.shape[1]
        if j < 1:
            need = next(n for n in range(1, 100000)
                        if run_rank(n, a, self.config.interrupted_confidence) >= 1)
            warnings.warn(f"monitor.interrupted_runs {a} needs at least {need}"
                          f" incident-free cal episodes, found {len(lowest)}: the alarm keeps "
                          f"the default threshold {self.default}; collect more evaluation "
                          "episodes", stacklevel=2)
            self.thresholds = [self.default] * k
            return self
        # an alarm iff a score is at or below the threshold: strictly below the j-th lowest
        self.thresholds = [float(np.nextafter(np.sort(lowest)[j - 1], -np.inf))] * k
        return self

    def thresholds_for(self, horizons: int) -> list[float]:
        """The thresholds of ``horizons`` columns: the fitted ones, or the default."""
        return list(self.thresholds) if self.fitted else [self.default] * horizons

    def __call__(self, scores: np.ndarray) -> np.ndarray:
        """Alarms (n, K) of scores (n, K)."""
        t = np.asarray(self.thresholds_for(scores.shape[1]))
        out = np.asarray(scores, float) <= t[None]
        if self.served is not None:
            out &= np.asarray(self.served, bool)[None]
        return out

    def when_shifted(self, alarm: np.ndarray, lower: np.ndarray, shifted: np.ndarray,
                     policy: str | None = None) -> np.ndarray:
        """``alarm`` (n, K) with the windows flagged ``shifted`` (n,) answered by ``policy``
        (default: the config's ``when_shifted``)."""
        policy = policy or self.config.when_shifted
        if policy not in WHEN_SHIFTED:
            raise ConfigError(f"when_shifted must be one of {list(WHEN_SHIFTED)}, got "
                              f"{policy!r}")
        out = np.array(alarm, bool)
        rows = np.asarray(shifted, bool)
        if policy == "alarm":
            out[rows] = True
        elif policy == "lower":
            out[rows] |= self(lower)[rows]
        return out


def run_rank(n: int, a: float, confidence: float | None = None) -> int:
    """The rank r of the n incident-free drives' ringing scores below whose r-th lowest
    the alarm rings: floor(a (n + 1)) (at most a of fresh drives interrupted, marginally
    over the draw of cal), or with ``confidence`` c the largest r with
    P(Binomial(n, a) < r) <= 1 - c (at most a, with probability c over the draw); 0: too
    few drives."""
    if confidence is None:
        return int(np.floor(a * (n + 1)))
    from scipy.stats import binom

    r = np.arange(1, n + 1)
    ok = binom.cdf(r - 1, n, a) <= 1 - confidence
    return int(r[ok].max()) if ok.any() else 0


def nth_lowest(scores: np.ndarray, n: int, m: int) -> np.ndarray:
    """Per step of a stream (T, K), the n-th smallest score of its last m steps (inf while
    fewer than n steps have passed): a debounced alarm is raised at t iff this is at or
    below the threshold."""
    s = np.asarray(scores, float)
    padded = np.concatenate([np.full((m - 1, *s.shape[1:]), np.inf), s])
    windows = np.lib.stride_tricks.sliding_window_view(padded, m, axis=0)  # (T, K, m)
    return np.partition(windows, n - 1, axis=-1)[..., n - 1]


def ringing_score(scores: np.ndarray, debounce: list[int] | None = None) -> float:
    """The highest threshold at which a drive's alarm would ring at some step: the lowest
    score of its stream (T, K) over steps and horizons, debounced by [n, m] if given."""
    s = np.asarray(scores, float)
    if debounce is None or not len(s):
        return float(s.min()) if s.size else float("inf")
    return float(nth_lowest(s, int(debounce[0]), int(debounce[1])).min())


class Debounce:
    """The served alarm of one drive, per horizon (``MonitorConfig.debounce``): raised once
    n of the last m steps' alarms hold, then cleared after ``clear_after`` steps in a row
    where the raise does not hold. ``reset`` at each new drive."""

    def __init__(self, debounce: list[int] | None, clear_after: int = 1) -> None:
        self.n, self.m = (1, 1) if debounce is None else (int(debounce[0]), int(debounce[1]))
        self.clear_after = int(clear_after)
        self.reset()

    @property
    def active(self) -> bool:
        """Whether it changes anything (not every step on its own)."""
        return (self.n, self.m, self.clear_after) != (1, 1, 1)

    def reset(self) -> None:
        self._recent: list[np.ndarray] = []
        self._raised: np.ndarray | None = None
        self._quiet: np.ndarray | None = None

    def __call__(self, alarm: np.ndarray) -> np.ndarray:
        """The served alarm (K,) at this step, given the step's own alarms (K,)."""
        a = np.asarray(alarm, bool)
        if self._raised is None:
            self._raised, self._quiet = np.zeros(a.shape, bool), np.zeros(a.shape, int)
        self._recent = [*self._recent[-(self.m - 1):], a] if self.m > 1 else [a]
        holds = np.sum(self._recent, axis=0) >= self.n
        self._quiet = np.where(holds, 0, self._quiet + 1)
        self._raised = holds | (self._raised & (self._quiet < self.clear_after))
        return self._raised.copy()

    def sequence(self, alarms: np.ndarray) -> np.ndarray:
        """The served alarms (T, K) of one drive's consecutive steps' own alarms (T, K), as
        a stream of its own (this one's state stays as it is)."""
        stream = copy.copy(self)
        stream.reset()
        return np.array([stream(a) for a in np.asarray(alarms, bool)]).reshape(
            np.shape(alarms))
