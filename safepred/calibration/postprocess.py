"""The pipeline's post-processor: what turns a label predictor's raw P(safe) into
calibrated chances with a bound, an alarm and a shift flag.

``PostProcessor`` is the one object that does it. It is owned by the task, fitted once
(``fit``, in the order ``STEPS`` declares: calibration, bin count and alarms on cal,
bounds on val, the shift score on cal frames, the valid input domain on train frames,
each in its own hook, and last, at registration, the blur it admits on blurred cal
frames) and applied by one call (``__call__``) in
``SafetyTask.test_step``, in ``SafetyMonitor`` and so in the pyfunc model; it is saved
with the registered model (``state`` / ``from_state``: plain arrays). Its parts each have
``fit(scores, labels, groups, known)``: scores and labels are (n, K) arrays (one column
per horizon), ``groups`` the independent unit (episode or block) of each row, ``known``
which labels a censored end left known.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from safepred.adaptation.domain import InputDomain, tolerates
from safepred.adaptation.mount import Mount
from safepred.adaptation.shift import LatentShift
from safepred.calibration.alarm import Alarm, MonitorConfig
from safepred.calibration.calibrators import (
    Calibration,
    CalibrationConfig,
    Calibrator,
    horizon_columns,
)
from safepred.calibration.conformal import (
    MIN_EPISODES,
    ConformalBounds,
    check_settings,
    concali,
)
from safepred.errors import ConfigError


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
    #: what the bin count minimises on cal: ``bound`` (the fewest bins within
    #: ``q_tolerance`` of the tightest mean bound) or ``bound_and_spread`` (each cal
    #: window's bound plus the spread, the standard deviation, of the chances its bin
    #: pools: a count cannot buy a tight bound by pooling windows at 0.05 with windows at 0.8)
    q_objective: str = "bound"
    m: int = 200
    n: int = 1000
    methods: list[str] = field(default_factory=lambda: ["valid", "paper"])
    bins: int = 10
    seed: int = 0
    #: random halvings of the val + test episodes for the re-split coverage (0: off)
    resplits: int = 20
    #: the valid method merges adjacent bins until each holds this many episodes showing
    #: its rarer outcome (0: off; ``conformal.MIN_EPISODES``)
    min_episodes: int = MIN_EPISODES
    #: the valid method cuts any bin wider than this in P(safe) into equal-width pieces
    #: (``conformal.cap_span``; None: off), so that a window's interval speaks of windows
    #: near it; the rare-outcome merge comes after and may widen a bin again
    max_span: float | None = None

    def __post_init__(self) -> None:
        try:
            check_settings(self.alpha, 10 if self.q is None else self.q, self.m, self.n,
                           self.methods)
            if not self.q_candidates or any(int(c) != c or c < 1 for c in self.q_candidates):
                raise ValueError(f"conformal q_candidates must be integers >= 1, got "
                                 f"{self.q_candidates}")
        except ValueError as exc:
            raise ConfigError(f"{exc} (--conformal.*)") from None
        if self.q_objective not in ("bound", "bound_and_spread"):
            raise ConfigError(f"conformal.q_objective must be bound or bound_and_spread, got "
                              f"{self.q_objective!r}")
        if self.bins < 1 or self.resplits < 0 or self.q_tolerance < 0 or self.min_episodes < 0:
            raise ConfigError("conformal.bins must be >= 1, conformal.resplits, "
                              "conformal.q_tolerance and conformal.min_episodes >= 0")
        if self.max_span is not None and not 0 < self.max_span <= 1:
            raise ConfigError(f"conformal.max_span must be in (0, 1] or null, got "
                              f"{self.max_span}")


def window_cost(bounds: ConformalBounds, g: np.ndarray) -> float:
    """The mean over windows ``g`` of their bin's bound plus the spread (standard deviation)
    of the chances their bin pools: what ``q_objective: bound_and_spread`` minimises."""
    g = np.asarray(g, float)
    bins = bounds.bin_of(g)
    spread = np.zeros(len(bounds.bounds))
    for i in np.unique(bins):
        spread[i] = g[bins == i].std()
    return float(np.mean(bounds.bounds[bins] + spread[bins]))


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
    def deployed(self) -> list[ConformalBounds] | None:
        """The bounds the monitor serves: ``valid`` when fitted, else the first method's
        (None before ``fit``)."""
        return self.bounds.get("valid") or next(iter(self.bounds.values()), None)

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
        for j, g, y, grp in horizon_columns(scores, labels, groups, known):
            widths, costs = {}, {}
            for q in sorted(set(c.q_candidates)):
                if len(g) >= 2 * q:
                    b = concali(g, y, c.alpha, q, c.m, c.n, "valid", c.seed + j, grp,
                                c.min_episodes, c.max_span)
                    widths[q], costs[q] = b.mean_bound, window_cost(b, g)
            if c.q_objective == "bound_and_spread":
                self.chosen_q.append(min(costs, key=lambda q: (costs[q], q)) if costs else 1)
                continue
            best = min(widths.values()) if widths else 0.0
            self.chosen_q.append(min((q for q, w in widths.items()
                                      if w <= best * (1 + c.q_tolerance)), default=1))
        return self.chosen_q

    def fit(self, scores, labels, groups=None, known=None) -> Conformal:
        """Fit every configured method per horizon on calibrated ``scores``."""
        c = self.config
        self.bounds = {method: [] for method in c.methods}
        for j, g, y, grp in horizon_columns(scores, labels, groups, known):
            for method in c.methods:
                q = max(1, min(self.q_for(method, j), len(g) // 2))
                self.bounds[method].append(concali(g, y, c.alpha, q, c.m, c.n, method,
                                                   c.seed + j, grp, c.min_episodes,
                                                   c.max_span))
        return self


@dataclass
class Scored:
    """One split's raw P(safe) (n, K), labels (n, K), which labels are known (n, K) and
    the independent unit (episode or block) of each row (n,) or None."""

    probs: np.ndarray
    labels: np.ndarray
    known: np.ndarray | None = None
    groups: np.ndarray | None = None
    #: the step each window ends at, in its episode (orders a drive's windows), or None
    ends: np.ndarray | None = None


#: (severity, adapted) -> per-horizon {auroc, ece, fpr} on blurred cal frames, their sharpness
BlurScore = Callable[[int, bool], tuple[list[dict[str, float]], np.ndarray]]


class PostProcessor:
    """Calibration, conformal bounds, alarm thresholds and the shift score of one model.

    Args:
        calibration, conformal, monitor: the settings of each part (defaults if None).
        threshold: P(safe) above which a window is labelled safe.
    """

    #: the steps, in the order they are fitted, and what each reads: the bounds are of
    #: calibrated scores, alarms on the lower end need the bounds, and val is read by the
    #: bounds only. Each step is one hook, ``_fit_<step>``; ``fit`` runs them in this order
    #: up to the domain, and the blur the domain admits is fitted last, by ``fit_blur``,
    #: when the model is registered (it scores blurred cal frames through the monitor)
    STEPS = (("calibration", "cal"), ("bins", "cal"), ("bounds", "val"), ("alarm", "cal"),
             ("shift", "cal frames"), ("domain", "train frames and actions"),
             ("mount", "train and cal frames"), ("blur", "cal, blurred"))

    def __init__(self, calibration: CalibrationConfig | None = None,
                 conformal: ConformalConfig | None = None, monitor: MonitorConfig | None = None,
                 threshold: float = 0.5) -> None:
        self.threshold = float(threshold)
        self.calibration = Calibration(calibration)
        self.conformal = Conformal(conformal)
        self.alarm = Alarm(monitor, default=self.threshold)
        self.shift: LatentShift | None = None
        #: the model's horizons (k), given to ``fit`` (what ``alarm_horizons`` names)
        self.horizons: list[int] | None = None
        #: the valid input domain (``fit_domain``); outside it the answer is an alarm
        self.domain: InputDomain | None = None
        #: the training view and its clean spread (``fit_mount``): a moved camera
        self.mount: Mount | None = None

    @classmethod
    def of(cls, calibrators: list[Calibrator] | None = None,
           bounds: list[ConformalBounds] | None = None, alarm: list[float] | None = None,
           alarm_on: str = "p_safe", threshold: float = 0.5,
           shift: LatentShift | None = None) -> PostProcessor:
        """A post-processor made of parts fitted elsewhere (benchmarks, tests, loading)."""
        post = cls(monitor=MonitorConfig(on=alarm_on), threshold=threshold)
        post.calibration.calibrators = list(calibrators or [])
        post.conformal.bounds = {"valid": list(bounds)} if bounds else {}
        post.alarm.thresholds = [float(t) for t in alarm or []]
        post.shift = shift
        return post

    @property
    def fitted(self) -> bool:
        """Whether the calibration (the first step) is fitted."""
        return self.calibration.fitted

    @property
    def camera_aspect(self) -> float:
        """The squeeze of the camera's picture into the frame that the mount check knows
        (``Mount.aspect``; 1.0 without a check): what a roll of this camera looks like."""
        return 1.0 if self.mount is None else self.mount.aspect

    @property
    def bounds(self) -> list[ConformalBounds] | None:
        """The deployed bounds per horizon (None when no bounds are fitted)."""
        return self.conformal.deployed

    def fit(self, cal: Scored, val: Scored, cal_latents: np.ndarray | None = None,
            domain: dict[str, Any] | None = None, horizons: list[int] | None = None,
            mount: dict[str, Any] | None = None) -> PostProcessor:
        """Fit every step of ``STEPS`` up to the mount, in order, each in its own hook:
        cal chooses calibrators, bin counts and alarm thresholds, val fits the bounds and
        nothing else, ``cal_latents`` (frame latents of the cal episodes) fit the shift
        score, ``domain`` (``fit_domain``'s arguments, from the training frames) the
        valid input domain and ``mount`` (``fit_mount``'s) the training view; a step
        whose data is not given is left as it is."""
        self.horizons = None if horizons is None else [int(k) for k in horizons]
        data = {"cal": cal, "val": val, "cal frames": cal_latents,
                "train frames and actions": domain, "train and cal frames": mount}
        for step, reads in self.STEPS:
            if reads in data:
                getattr(self, f"_fit_{step}")(data[reads])
        return self

    def _fit_calibration(self, cal: Scored) -> None:
        self.calibration.fit(cal.probs, cal.labels, cal.groups, cal.known)

    def _fit_bins(self, cal: Scored) -> None:
        if self.conformal.config.q is None:
            self.conformal.choose_bins(self.calibration(cal.probs), cal.labels, cal.groups,
                                       cal.known)

    def _fit_bounds(self, val: Scored) -> None:
        self.conformal.fit(self.calibration(val.probs), val.labels, val.groups, val.known)

    def _fit_alarm(self, cal: Scored) -> None:
        g = self.calibration(cal.probs)
        self.alarm.fit(self.alarm_scores(g, self._static(g)[0]), cal.labels, cal.groups,
                       cal.known, cal.ends, self.horizons)

    def _fit_shift(self, cal_latents: np.ndarray | None) -> None:
        if cal_latents is not None:
            self.shift = LatentShift(self.alarm.config.shift_quantile).fit(cal_latents)

    def _fit_domain(self, inputs: dict[str, Any] | None) -> None:
        if inputs is not None:
            self.fit_domain(**inputs)

    def fit_domain(self, actions: np.ndarray, intensities: np.ndarray,
                   exposure_free: bool = False, sharpnesses: np.ndarray | None = None,
                   spreads: np.ndarray | None = None, still: int | None = None
                   ) -> PostProcessor:
        """The valid input domain from the training frames' actions (n, A), mean
        intensities (n,), ``sharpness`` (n, 2), ``spread`` (n, 2) and longest run of identical
        frames (a step of ``STEPS`` that reads no score); as in ``InputDomain.fit``."""
        self.domain = InputDomain().fit(actions, intensities, exposure_free, sharpnesses,
                                        spreads, still)
        return self

    def _fit_mount(self, inputs: dict[str, Any] | None) -> None:
        if inputs is not None:
            self.fit_mount(**inputs)

    def fit_mount(self, reference: np.ndarray, clean: list[np.ndarray],
                  ground: bool = False, aspect: float = 1.0, lag: int = 0) -> PostProcessor:
        """The training view (the train frames' mean grey frame) and how far clean cal
        deployments' estimates of a move stray (``Mount.fit``); ``ground``: the camera
        looks ahead over the ground (``System.ground_camera``); ``aspect``: its picture's
        squeeze into the frame (``System.camera_aspect``); ``lag``: frames a frame
        waits in its drive before it joins the running mean (``Mount``; the reference
        taken likewise, ``mount.joined``). Too few cal drives leave no mount fitted (a
        warning says so)."""
        try:
            self.mount = Mount(ground=ground, aspect=aspect, lag=lag).fit(reference, clean)
        except ValueError as exc:
            warnings.warn(f"no camera-mount check: {exc}", stacklevel=2)
            self.mount = None
        return self

    def fit_blur(self, score: BlurScore, adapts: bool = False, severities=(1, 2, 3)
                 ) -> list[tuple[int, bool]]:
        """The last step: admit into the domain the strongest blur (``severities`` in
        turn) under which the fitted pipeline reads cal frames as well as sharp ones
        (``domain.tolerates``). ``score(severity, adapted)`` gives per horizon the AUROC,
        ECE and alarm FPR on the cal frames blurred at ``severity`` (0: sharp), with every
        frame scored, and those frames' sharpness; ``adapts``: also try a monitor whose
        normalisation adapts to them, for the bound it uses while adapting. Returns what
        was admitted: (severity, adapted) pairs."""
        domain = self.domain
        if domain is None or not domain.fitted or not domain.judges_blur:
            return []
        modes = [False, True] if adapts else [False]
        bound, domain.sharpness_low = domain.sharpness_low, np.zeros(0)  # score every frame
        admitted = []
        try:
            with tqdm(total=1 + len(severities) * len(modes),
                      desc="blur tolerance (cal)") as bar:
                clean, _ = score(0, False)
                bar.update()
                for adapted in modes:
                    found = None
                    for severity in severities:
                        bar.update()
                        rows, sharp = score(severity, adapted)
                        if not tolerates(clean, rows):
                            break
                        found = severity, sharp
                    if found is not None:
                        admitted.append((*found, adapted))
                bar.total = bar.n  # the severities a miss cut short were never tried
                bar.set_postfix(admitted=", ".join(
                    f"blur-{n}{' adapted' if a else ''}" for n, _, a in admitted) or "none")
        finally:
            domain.sharpness_low = bound
        for severity, values, adapted in admitted:
            domain.admit_blur(severity, values, adapted)
        return [(n, a) for n, _, a in admitted]

    def _static(self, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        bounds = self.bounds
        if not bounds:
            return g.copy(), g.copy()
        ends = [b.interval(g[:, j]) for j, b in enumerate(bounds)]
        return np.stack([e[0] for e in ends], 1), np.stack([e[1] for e in ends], 1)

    def alarm_scores(self, g: np.ndarray, lower: np.ndarray) -> np.ndarray:
        """What the alarm compares (``monitor.on``): the chances ``g`` or the lower ends."""
        if self.alarm.config.on == "lower":
            if not self.bounds:
                raise ConfigError("alarms on the lower end (monitor.on: lower) need the "
                                  "conformal bounds fitted")
            return lower
        return g

    def __call__(self, raw: np.ndarray, online=None, latents: np.ndarray | None = None,
                 out_of_domain: np.ndarray | None = None, recalibration=None,
                 online_alarm=None, when_shifted: str | None = None) -> dict[str, np.ndarray]:
        """Everything the model answers for raw P(safe) (n, K): ``p_safe`` (calibrated),
        ``lower`` / ``upper`` (the fitted bounds, or ``online``'s adapted ones: an
        ``OnlineBounds``), ``safe`` (0/1), ``alarm``, ``raw`` and, given the windows' last
        frame latents (n, D) and a fitted shift score, ``shift_score`` and ``shifted`` (and
        the shifted windows' alarm as ``monitor.when_shifted`` says).
        Given ``out_of_domain`` (n,) (``InputDomain.outside``), those windows are never
        called safe: ``safe`` 0, ``alarm`` raised, ``out_of_domain`` set. Given
        ``recalibration`` (an ``OnlineRecalibration``), ``p_safe`` is its map of the fitted
        chance, which is kept as ``p_fitted``, and ``adapted`` says whether it has moved.
        Given ``online_alarm`` (an ``OnlineAlarm``), its tracked thresholds replace the
        fitted ones and are kept as ``alarm_threshold`` (n, K). ``when_shifted``: a
        monitor's own policy for shifted windows (default: the fitted config's)."""
        raw = np.asarray(raw, float)
        p = self.calibration(raw) if self.fitted else raw.copy()
        fitted = p
        if recalibration is not None:
            p = recalibration(p)
        if online is not None:
            ends = [online.interval(j, p[:, j]) for j in range(p.shape[1])]
            lower, upper = np.stack([e[0] for e in ends], 1), np.stack([e[1] for e in ends], 1)
        else:
            lower, upper = self._static(p)
        rule = self.alarm if online_alarm is None else online_alarm
        out = {"p_safe": p, "lower": lower, "upper": upper,
               "safe": (p > self.threshold).astype(np.int64),
               "alarm": rule(self.alarm_scores(p, lower)), "raw": raw}
        if online_alarm is not None:
            out["alarm_threshold"] = np.repeat(online_alarm.thresholds[None], len(p), 0)
        if recalibration is not None:
            out["p_fitted"] = fitted
            out["adapted"] = np.full(len(p), bool(recalibration.updates.any()))
        if self.shift is not None and self.shift.fitted and latents is not None:
            score = self.shift.score(latents)
            out["shift_score"], out["shifted"] = score, score > self.shift.threshold
            out["alarm"] = self.alarm.when_shifted(out["alarm"], lower, out["shifted"],
                                                   when_shifted)
        if out_of_domain is not None:  # the model's chance stays, vouched for by nothing
            ood = np.asarray(out_of_domain, bool)
            out["safe"][ood] = 0
            out["alarm"][ood] = True
            out["lower"][ood], out["upper"][ood] = 0.0, 1.0
            out["out_of_domain"] = ood
        return out

    def state(self) -> dict:
        """Plain numbers, strings and arrays (what a weights-only file may hold)."""
        return {"threshold": self.threshold,
                "calibrators": [c.state() for c in self.calibration.calibrators],
                "bounds": {m: [b.state() for b in bs] for m, bs in self.conformal.bounds.items()},
                "chosen_q": [int(q) for q in self.conformal.chosen_q],
                "alarm": [float(t) for t in self.alarm.thresholds],
                "alarm_on": str(self.alarm.config.on),
                "max_fpr": self.alarm.config.max_fpr,
                "interrupted_runs": self.alarm.config.interrupted_runs,
                "interrupted_confidence": self.alarm.config.interrupted_confidence,
                "debounce": None if self.alarm.config.debounce is None else
                [int(v) for v in self.alarm.config.debounce],
                "clear_after": int(self.alarm.config.clear_after),
                "alarm_horizons": None if self.alarm.config.alarm_horizons is None else
                [int(k) for k in self.alarm.config.alarm_horizons],
                "alarm_served": None if self.alarm.served is None else
                [bool(v) for v in self.alarm.served],
                "when_shifted": str(self.alarm.config.when_shifted),
                "adapt": str(self.alarm.config.adapt),
                "adapt_momentum": float(self.alarm.config.adapt_momentum),
                "adapt_reset": str(self.alarm.config.adapt_reset),
                "memo": str(self.alarm.config.memo),
                "memo_views": int(self.alarm.config.memo_views),
                "memo_lr": float(self.alarm.config.memo_lr),
                "shift": None if self.shift is None or not self.shift.fitted else
                self.shift.state(),
                "domain": None if self.domain is None else self.domain.state(),
                "mount": str(self.alarm.config.mount),
                "mount_fitted": None if self.mount is None else self.mount.state()}

    @classmethod
    def from_state(cls, state: dict) -> PostProcessor:
        """The post-processor that ``state`` describes (fitted as it was saved)."""
        # settings a file from before them lacks keep the config's defaults
        later = {k: state[k] for k in ("when_shifted", "adapt", "adapt_momentum",
                                       "adapt_reset", "memo", "memo_views", "memo_lr",
                                       "interrupted_runs", "interrupted_confidence",
                                       "debounce", "clear_after",
                                       "alarm_horizons", "mount")
                 if k in state}
        post = cls(monitor=MonitorConfig(max_fpr=state.get("max_fpr"), on=state["alarm_on"],
                                         **later),
                   threshold=state["threshold"])
        post.calibration.calibrators = [Calibrator.from_state(c) for c in state["calibrators"]]
        post.conformal.bounds = {m: [ConformalBounds.from_state(b) for b in bs]
                                 for m, bs in state["bounds"].items()}
        post.conformal.chosen_q = list(state.get("chosen_q") or [])
        post.alarm.thresholds = list(state["alarm"])
        post.alarm.served = state.get("alarm_served")
        post.shift = None if state.get("shift") is None else LatentShift.from_state(state["shift"])
        post.domain = None if state.get("domain") is None else \
            InputDomain.from_state(state["domain"])
        post.mount = None if state.get("mount_fitted") is None else \
            Mount.from_state(state["mount_fitted"])
        return post
