"""Evaluation: a fitted monitor's answers on recorded episodes, with the truth beside them."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm.auto import tqdm

from safepred.atomic import atomic_path
from safepred.calibration.alarm import Debounce
from safepred.calibration.metrics import auroc, brier_score, ece, f1_score, false_positive_rate
from safepred.data.windows import future_labels

if TYPE_CHECKING:  # the monitor is what is evaluated, not what evaluation is built on
    from safepred.monitor import SafetyMonitor


def score_store(monitor: SafetyMonitor, store, images=None, progress: bool = False,
                names: list[str] | None = None, deployment: bool = False
                ) -> dict[str, np.ndarray]:
    """Every window of every episode of an episode store (or of its episodes ``names``),
    scored and labelled: each output of ``predict_episode`` concatenated over episodes
    ((N, K) per horizon, (N,) per window), with ``y`` and ``known`` (N, K), the
    failure-aware labels, and ``episode`` (N,), the episode's index in ``store.names()``
    (or ``names``; the independent unit). ``images(frames, e)`` transforms an episode's
    frames before scoring (a camera degradation). ``deployment``: the episodes are one
    deployment in order, so what the monitor learns of its camera's mount over one drive
    carries to the next (``MonitorLoop.mount_tracker``), as ``step`` over the drives would;
    otherwise each drive is a deployment of its own."""
    parts: dict[str, list[np.ndarray]] = {}
    names = store.names() if names is None else list(names)
    mount = monitor.mount_tracker() if deployment else None
    for e, name in enumerate(tqdm(names, desc="scoring", disable=not progress)):
        ep = store.load(name)
        frames = np.asarray(ep.images)
        out = monitor.predict_episode(frames if images is None else images(frames, e),
                                      np.asarray(ep.actions), mount=mount)
        if not out:
            continue
        ends = np.arange(monitor.window - 1, len(ep))
        out["y"], out["known"] = future_labels(np.asarray(ep.safe), monitor.horizons,
                                               monitor.label, ends,
                                               ep.meta.get("end") == "failure")
        out["episode"] = np.full(len(ends), e)
        for key, value in out.items():
            parts.setdefault(key, []).append(np.asarray(value))
    return {k: np.concatenate(v) for k, v in parts.items()}


def store_truths(store, names: list[str] | None = None) -> dict[int, tuple[np.ndarray, bool]]:
    """Each episode's unsafe steps and whether a failure ended it, by its index in
    ``store.names()`` (or ``names``): what ``score_store``'s drives are judged against."""
    names = store.names() if names is None else list(names)
    out = {}
    for e, name in enumerate(names):
        ep = store.load(name)
        out[e] = (~np.asarray(ep.safe, bool), ep.meta.get("end") == "failure")
    return out


def pool_drives(pool: dict[str, np.ndarray], alarm: np.ndarray,
                truths: dict[int, tuple[np.ndarray, bool]], eps=None) -> list[Drive]:
    """The drives ``eps`` (default: every episode) of a ``score_store`` pool answered with
    ``alarm`` (N, K) at their windows, which end at each episode's last steps."""
    out = []
    for e in np.unique(pool["episode"]) if eps is None else eps:
        rows = pool["episode"] == e
        unsafe, failure = truths[int(e)]
        ends = np.arange(len(unsafe) - rows.sum(), len(unsafe))
        out.append(Drive.answering(alarm[rows], ends, unsafe, failure))
    return out


def cached_scores(monitor: SafetyMonitor, store, cache: str | Path | None = None,
                  progress: bool = True) -> dict[str, np.ndarray]:
    """``score_store``'s arrays of every episode of ``store``: read from the ``cache`` .npz
    when it exists, else scored and, given a ``cache``, written there (through a temporary
    name) for another audit of the same pool and model. The per-window ``reason`` (text) is
    not kept: an .npz holds no objects without pickle."""
    if cache is not None and Path(cache).exists():
        with np.load(cache) as z:
            return dict(z)
    pool = score_store(monitor, store, progress=progress)
    if cache is not None:
        with atomic_path(cache) as tmp, open(tmp, "wb") as f:
            np.savez(f, **{k: v for k, v in pool.items() if v.dtype != object})
    return pool


# ----------------------------------------------------------------- per drive, not per window
#
# A person on the car asks per drive: was each incident warned of, how early, how many good
# runs did the alarm stop, how often did it ring for nothing, how often did it flicker. Each
# of these is defined once, here, for the test step, replay and the audits alike.


#: the window metrics of one horizon (``window_metrics``): F1 / FPR of the chance at the
#: threshold and of the alarm as served (an alarm = called unsafe), ECE, Brier, AUROC
WINDOW_METRICS = ("f1", "fpr", "f1_alarm", "fpr_alarm", "ece", "brier", "auroc", "windows",
                  "unsafe_fraction")


def window_metrics(g: np.ndarray, y: np.ndarray, alarm: np.ndarray | None = None,
                   threshold: float = 0.5, keys: tuple[str, ...] = WINDOW_METRICS
                   ) -> dict[str, float]:
    """One horizon's window metrics (``WINDOW_METRICS``, those of ``keys``) of the chances
    ``g`` and the known labels ``y`` (safe 1), with the served ``alarm`` for the alarm's
    F1 / FPR: what replay, predict and the audits report, defined once."""
    g, y = np.asarray(g, float), np.asarray(y, float)
    rules = {"f1": lambda: f1_score(y, g > threshold),
             "fpr": lambda: false_positive_rate(y, g > threshold),
             "f1_alarm": lambda: f1_score(y, ~np.asarray(alarm, bool)),
             "fpr_alarm": lambda: false_positive_rate(y, ~np.asarray(alarm, bool)),
             "ece": lambda: ece(g, y), "brier": lambda: brier_score(g, y),
             "auroc": lambda: auroc(g, y), "windows": lambda: float(len(y)),
             "unsafe_fraction": lambda: float(1 - y.mean())}
    return {k: rules[k]() for k in keys if alarm is not None or not k.endswith("_alarm")}


@dataclass
class Drive:
    """One episode as the monitor answered it, step by step.

    Attributes:
        alarm: (T, K) bool, the alarm per horizon at each step (ignored where not answered).
        answered: (T,) bool, the steps the model scored (not warming up, not refused).
        unsafe: (T,) bool, the true unsafe steps.
        failure_end: the episode ended in a failure (absorbing: every step after its end
            counts as unsafe); otherwise it was censored (a time limit, the recording's end).
    """

    alarm: np.ndarray
    answered: np.ndarray
    unsafe: np.ndarray
    failure_end: bool

    @classmethod
    def answering(cls, alarm: np.ndarray, ends: np.ndarray, unsafe: np.ndarray,
                  failure_end: bool) -> Drive:
        """The drive whose answers ``alarm`` (n, K) came at the steps ``ends`` (n,) of an
        episode with the true ``unsafe`` steps (T,)."""
        unsafe = np.asarray(unsafe, bool)
        a = np.zeros((len(unsafe), np.shape(alarm)[1]), bool)
        answered = np.zeros(len(unsafe), bool)
        a[ends], answered[ends] = np.asarray(alarm, bool), True
        return cls(a, answered, unsafe, bool(failure_end))


def served(drives: list[Drive], debounce: Debounce) -> list[Drive]:
    """``drives`` with each one's alarm as a monitor serves it over the drive
    (``monitor.debounce``, over its answered steps in order)."""
    if not debounce.active:
        return drives
    out = []
    for d in drives:
        a = np.zeros_like(d.alarm)
        a[d.answered] = debounce.sequence(d.alarm[d.answered])
        out.append(Drive(a, d.answered, d.unsafe, d.failure_end))
    return out


def incidents(unsafe: np.ndarray, failure_end: bool) -> np.ndarray:
    """The steps at which an episode enters unsafe: each unsafe step that follows a safe one
    (or opens the episode), and the step after the last where a failure ended it while the
    last step was still safe."""
    u = np.asarray(unsafe, bool)
    steps = np.flatnonzero(u & ~np.concatenate([[False], u[:-1]]))
    if failure_end and (len(u) == 0 or not u[-1]):
        steps = np.append(steps, len(u))
    return steps


def drive_counts(alarm: np.ndarray, answered: np.ndarray, unsafe: np.ndarray,
                 failure_end: bool, k: int) -> dict[str, Any]:
    """One drive's episode-level counts for an alarm stream (T,) read at horizon ``k``.

    * an incident (``incidents``) counts where the monitor answered the step before it;
      it is warned when an answered step in the ``k`` steps before it raised the alarm,
      and its lead is the distance from the earliest such alarm to the incident (1..k);
      ``onsets`` are the considered incidents' steps and ``lead_of`` each one's lead (0:
      not warned);
    * a nuisance alarm is an answered alarm step with no unsafe step from it through k
      steps on (steps past a failure end are unsafe; past a censored end unknown, so
      such an alarm is not counted either way);
    * a good run is a drive with no unsafe step over the steps the monitor answered (from
      its first answer to its last) and no failure end after its last; it is interrupted
      when any answered step raised the alarm;
    * a toggle is an alarm change between two consecutive answered steps.

    A drive may be part of an episode (a block of the test split): the truth is the whole
    episode's, the answered steps the drive's.
    """
    ok = np.asarray(answered, bool)
    a = np.asarray(alarm, bool) & ok
    u = np.asarray(unsafe, bool)
    n = len(u)
    steps = np.flatnonzero(ok)
    onsets: list[int] = []
    lead_of: list[int] = []
    for t in incidents(u, failure_end):
        if t < 1 or not ok[t - 1]:  # the monitor was not answering just before it
            continue
        lo = max(t - k, 0)
        hits = np.flatnonzero(a[lo:t])
        onsets.append(int(t))
        lead_of.append(int(t - (lo + hits[0])) if len(hits) else 0)
    leads = [x for x in lead_of if x]
    # the unsafe steps and known steps through k past the end (absorbing or censored)
    ext = np.concatenate([u, np.full(k, failure_end)])
    known = np.concatenate([np.ones(n, bool), np.full(k, failure_end)])
    c_unsafe = np.concatenate([[0], np.cumsum(ext)])
    c_known = np.concatenate([[0], np.cumsum(known)])
    i = np.flatnonzero(a)
    ahead = c_unsafe[i + k + 1] - c_unsafe[i]  # unsafe steps in [i, i + k]
    full = (c_known[i + k + 1] - c_known[i]) == k + 1
    nuisance = int(((ahead == 0) & full).sum())
    good = bool(len(steps)) and not u[steps[0]:steps[-1] + 1].any() and \
        not (failure_end and steps[-1] == n - 1)
    both = ok[1:] & ok[:-1]
    toggles = int((a[1:] != a[:-1])[both].sum())
    return {"incidents": len(onsets), "leads": leads, "onsets": onsets, "lead_of": lead_of,
            "nuisance": nuisance,
            "good": good, "interrupted": good and bool(a.any()), "steps": int(ok.sum()),
            "toggles": toggles}


def counts(drives: list[Drive], j: int | None, k: int) -> list[dict[str, Any]]:
    """``drive_counts`` of every drive for the alarm of horizon column ``j`` (None: any
    horizon's) read at horizon ``k``."""
    return [drive_counts(d.alarm.any(1) if j is None else d.alarm[:, j], d.answered,
                         d.unsafe, d.failure_end, k) for d in drives]


def episode_metrics(drives: list[Drive], horizons: list[int], fps: float | None = None,
                    prefix: str = "episodes/") -> dict[str, float]:
    """The episode-level view of ``drives``, per horizon (``_k30``) and for the alarm as
    served (``_any``: any horizon's alarm, read at the longest horizon): incidents warned
    and the warned share, the lead (median and p10, in steps, and in seconds at ``fps``),
    nuisance alarms per 1,000 answered steps (and per minute), the share of good runs
    interrupted, and alarm toggles per 1,000 answered steps (``drive_counts``). A share
    with nothing to count is nan."""
    out: dict[str, float] = {f"{prefix}drives": float(len(drives))}
    if not drives:
        return out
    names = [(f"k{k}", j, k) for j, k in enumerate(horizons)] + [("any", None, max(horizons))]
    for suffix, j, k in names:
        rows = counts(drives, j, k)
        leads = np.array([x for r in rows for x in r["leads"]], float)
        incidents_ = sum(r["incidents"] for r in rows)
        steps = sum(r["steps"] for r in rows)
        good = sum(r["good"] for r in rows)
        m = {"incidents": float(incidents_),
             "warned": len(leads) / incidents_ if incidents_ else np.nan,
             "lead_median": float(np.median(leads)) if len(leads) else np.nan,
             "lead_p10": float(np.percentile(leads, 10)) if len(leads) else np.nan,
             "nuisance_per_1000": 1000 * sum(r["nuisance"] for r in rows) / steps
             if steps else np.nan,
             "good_runs": float(good),
             "interrupted": sum(r["interrupted"] for r in rows) / good if good else np.nan,
             "toggles_per_1000": 1000 * sum(r["toggles"] for r in rows) / steps
             if steps else np.nan}
        if fps:
            m["lead_median_seconds"] = m["lead_median"] / fps
            m["lead_p10_seconds"] = m["lead_p10"] / fps
            m["nuisance_per_minute"] = m["nuisance_per_1000"] * fps * 60 / 1000
        out.update({f"{prefix}{key}_{suffix}": float(v) for key, v in m.items()})
    return out


def leads_by_onset(drives: list[Drive], j: int | None, k: int,
                   edges: list[int]) -> list[dict[str, float]]:
    """The warned share and the lead (median, p10) of ``drives``' incidents grouped by the
    step of the drive at which each one came (``edges`` split them: before the first, from
    one to the next, from the last on), for horizon column ``j`` (None: any horizon's)
    read at ``k``. An incident soon after a drive starts cannot be warned more steps
    ahead than the monitor has answered."""
    rows = counts(drives, j, k)
    onsets = np.array([t for r in rows for t in r["onsets"]], int)
    lead = np.array([x for r in rows for x in r["lead_of"]], int)
    bounds = [0, *edges, np.inf]
    out = []
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        sel = (onsets >= lo) & (onsets < hi)
        warned = lead[sel][lead[sel] > 0]
        out.append({"from": float(lo), "to": float(hi),
                    "incidents": float(sel.sum()),
                    "warned": len(warned) / sel.sum() if sel.any() else np.nan,
                    "lead_median": float(np.median(warned)) if len(warned) else np.nan,
                    "lead_p10": float(np.percentile(warned, 10)) if len(warned) else np.nan})
    return out


def windows_to_drives(alarm: np.ndarray, episode: np.ndarray, end: np.ndarray,
                      truths: dict[int, tuple[np.ndarray, bool]],
                      unit: np.ndarray | None = None) -> list[Drive]:
    """Drives from per-window alarms (n, K): ``episode`` and ``end`` say which episode and
    step each window answered; ``truths`` gives each episode's unsafe steps and whether a
    failure ended it. With ``unit`` (the independent unit of each window: an episode, or
    a block of one), each unit is a drive of its own, judged against its episode's truth."""
    groups = episode if unit is None else unit
    rows = [groups == g for g in np.unique(groups)]
    return [Drive.answering(alarm[r], end[r], *truths[int(episode[r][0])]) for r in rows]


def episode_table(metrics: dict[str, float], horizons: list[int],
                  prefix: str = "episodes/") -> str:
    """``episode_metrics``' numbers as a Markdown table, one row per horizon and the
    served alarm (``any``); empty where there are none."""
    if f"{prefix}warned_any" not in metrics:
        return ""

    def cell(key: str, fmt: str) -> str:
        x = metrics.get(f"{prefix}{key}")
        return "–" if x is None or x != x else format(x, fmt)

    lines = [f"{cell('drives', '.0f')} drives, the alarm as served per drive:", "",
             "| alarm | incidents | warned | lead median (p10), steps | good runs "
             "interrupted | nuisance / 1,000 steps | toggles / 1,000 steps |",
             "|---|---|---|---|---|---|---|"]
    for s in [*(f"k{k}" for k in horizons), "any"]:
        lines.append(f"| {s} | {cell(f'incidents_{s}', '.0f')} | {cell(f'warned_{s}', '.3f')} "
                     f"| {cell(f'lead_median_{s}', '.0f')} ({cell(f'lead_p10_{s}', '.0f')}) | "
                     f"{cell(f'interrupted_{s}', '.3f')} of {cell(f'good_runs_{s}', '.0f')} | "
                     f"{cell(f'nuisance_per_1000_{s}', '.1f')} | "
                     f"{cell(f'toggles_per_1000_{s}', '.1f')} |")
    return "\n".join(lines)
