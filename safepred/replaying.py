"""Replaying drives through a monitor, frame by frame, as the robot's loop would: the
library behind ``safepred replay``. Each step's answer is written to a CSV per drive and the
first drives get a timeline figure (P(safe) with its interval, the true future safety, the
alarms and the shift score); the metrics are the window metrics of the served chance and
alarm (``evaluation.window_metrics``), the intervals' coverage, and the per-drive ones
(``evaluation.episode_metrics``)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from tqdm.auto import tqdm

from safepred.calibration.online import OnlineConfig, static_coverage
from safepred.data.windows import future_labels
from safepred.errors import DataError
from safepred.evaluation import Drive, episode_metrics, window_metrics
from safepred.oracle import drive_ceiling


def replay(monitor, drives, out: Path, online: OnlineConfig, figures: int = 5,
           progress: bool = True, oracle: bool = False, fps: float | None = None
           ) -> dict[str, float]:
    """Run ``monitor`` over ``drives`` frame by frame; write CSVs / figures under ``out``;
    return the replay's metrics: per window, and per drive (``episodes/*``, the alarm as
    served over the steps the model scored; seconds at ``fps``), with ``oracle`` the state
    oracle's beside them.

    Raises:
        DataError: no drive as long as the model's window, or (``oracle``) fewer than two
            with true states.
    """
    out.mkdir(parents=True, exist_ok=True)
    if online.enabled:
        monitor.enable_online(online)
    monitor.reset()
    ks = monitor.horizons
    scores = [[] for _ in ks]
    lowers = [[] for _ in ks]
    truths = [[] for _ in ks]
    alarms = [[] for _ in ks]
    shift_scores, shifted_flags = [], []
    why: dict[str, list[np.ndarray]] = {"out_of_domain": [], "adapted": [],
                                        "mount_moved": []}
    answered = []  # (states, actions, ends, labels, known) of the drives with true states
    per_drive: list[Drive] = []  # the alarm as served, step by step
    drives = list(drives)
    short: list[str] = []
    for e, (name, images, actions, safe, failure, states) in enumerate(
            tqdm(drives, desc="replay", unit="drive", disable=not progress)):
        monitor.new_episode()
        rows = []
        for t in range(len(safe)):
            res = monitor.step(images[t], actions[t], safe=bool(safe[t]))
            if res["status"] == "error":
                raise DataError(f"{name}, step {t}: the monitor failed ({res['reason']})")
            if res["status"] == "scored":
                rows.append((t, res))
        monitor.end_episode(failure)
        if not rows:
            short.append(f"{name} ({len(safe)} frames)")
            continue
        ends = np.array([t for t, _ in rows])
        y, known = future_labels(safe, ks, monitor.label, ends, failure)
        per_drive.append(Drive.answering([res["alarm"] for _, res in rows], ends,
                                         ~np.asarray(safe, bool), failure))
        if oracle and states is not None:
            answered.append((states, np.asarray(actions, np.float32), ends, y, known))
        with open(out / f"{name}.csv", "w", newline="") as f:
            w = csv.writer(f)
            head = ["t", "safe"]
            for k in ks:
                head += [f"p_safe_k{k}", f"lower_k{k}", f"upper_k{k}", f"alarm_k{k}",
                         f"true_k{k}"]
            w.writerow(head + ["shift_score", "shifted", "out_of_domain", "adapted",
                               "mount_dx", "mount_dy", "mount_roll", "mount_moved", "reason"])
            for r, (t, res) in enumerate(rows):
                cells = [t, int(safe[t])]
                for j in range(len(ks)):
                    cells += [f"{res['p_safe'][j]:.4f}", f"{res['lower'][j]:.4f}",
                              f"{res['upper'][j]:.4f}", int(res["alarm"][j]),
                              int(y[r, j]) if known[r, j] else ""]
                move = res.get("mount", np.full(3, np.nan))
                cells += [f"{float(res.get('shift_score', np.nan)):.3f}",
                          int(res.get("shifted", False)), _flag(res, "out_of_domain"),
                          _flag(res, "adapted"), *(f"{float(v):.2f}" for v in move),
                          _flag(res, "mount_moved"), res.get("reason", "")]
                w.writerow(cells)
        for j in range(len(ks)):
            ok = known[:, j]
            scores[j].append(np.array([res["p_safe"][j] for _, res in rows])[ok])
            lowers[j].append(np.array([res["lower"][j] for _, res in rows])[ok])
            alarms[j].append(np.array([res["alarm"][j] for _, res in rows])[ok])
            truths[j].append(y[ok, j])
        for key, flags in why.items():  # why the answer is what it is, per step
            flags.append(np.array([_flag(res, key) for _, res in rows], bool))
        if "shift_score" in rows[0][1]:
            shift_scores.append(np.array([float(res["shift_score"]) for _, res in rows]))
            shifted_flags.append(np.array([bool(res["shifted"]) for _, res in rows]))
        if e < figures:
            _figure(name, rows, safe, y, known, ks, out / f"{name}.png")
    if short:
        print(f"[safepred] {len(short)} drive(s) shorter than the model's window of "
              f"{monitor.window} frames gave no prediction: {', '.join(short[:5])}", flush=True)
    if len(short) == len(drives):
        raise DataError(f"no drive is as long as the model's window of {monitor.window} frames "
                        f"({len(drives)} drive(s) given); replay longer drives")
    metrics: dict[str, float] = {"drives": float(len(drives)), "drives_too_short":
                                 float(len(short))}
    for j, k in enumerate(ks):
        if not scores[j]:
            continue
        g, yt, al = (np.concatenate(scores[j]), np.concatenate(truths[j]),
                     np.concatenate(alarms[j]))
        metrics.update({f"{name}_k{k}": v for name, v in window_metrics(
            g, yt, al, keys=("f1_alarm", "fpr_alarm", "ece", "auroc", "windows")).items()})
        if monitor.bounds:
            per_bin = static_coverage(monitor.bounds[j], g, yt, online.recent, online.min_count)
            metrics[f"static_coverage_k{k}"] = float(np.nanmean(per_bin))
            metrics[f"static_coverage_min_bin_k{k}"] = float(np.nanmin(per_bin)) \
                if np.isfinite(per_bin).any() else float("nan")
        if monitor.online is not None:
            r, miss = monitor.online.resolved[j], monitor.online.misses[j]
            with np.errstate(invalid="ignore"):
                per_bin = 1 - miss / np.where(r > 0, r, np.nan)
            metrics[f"online_coverage_k{k}"] = float(np.nanmean(per_bin))
            metrics[f"online_coverage_min_bin_k{k}"] = float(np.nanmin(per_bin))
            metrics[f"online_mean_bound_k{k}"] = float(np.mean(monitor.online.c[j]))
        if monitor.online_alarm is not None:
            tracked = monitor.online_alarm
            metrics[f"alarm_threshold_k{k}"] = float(tracked.thresholds[j])
            metrics[f"alarm_pass_rate_k{k}"] = float(tracked.pass_rate()[j])
            metrics[f"alarm_pass_bound_k{k}"] = float(tracked.pass_bound()[j])
    metrics.update(episode_metrics(per_drive, list(ks), fps))
    for key, flags in why.items():
        metrics[f"{key}_fraction"] = float(np.concatenate(flags).mean())
    if shift_scores:
        s = np.concatenate(shift_scores)
        metrics["shift_score_mean"] = float(s.mean())
        metrics["shifted_fraction"] = float(np.concatenate(shifted_flags).mean())
    if oracle:
        metrics.update(_oracle(answered, monitor, metrics))
    return metrics


def _oracle(answered, monitor, metrics: dict[str, float]) -> dict[str, float]:
    """The state oracle on the replayed drives (``oracle.drive_ceiling``), at the alarm's
    measured FPR per horizon."""
    if len(answered) < 2:
        raise DataError(f"--oracle needs the true states of at least two drives as long as "
                        f"the model's window, got {len(answered)}; replay more or longer "
                        f"simulated drives (--episodes 2 or more)")
    ks = monitor.horizons
    return drive_ceiling(*(list(a) for a in zip(*answered, strict=True)), monitor.window,
                         ks, [metrics.get(f"fpr_alarm_k{k}", float("nan")) for k in ks])


def _flag(res: dict, key: str) -> int:
    """Whether a step's answer carries ``key`` (``out_of_domain``, ``adapted``): 0 or 1."""
    return int(np.any(res.get(key, False)))


def _figure(name, rows, safe, y, known, ks, path: Path) -> None:
    t = np.array([r[0] for r in rows])
    fig = Figure(figsize=(11, 2.4 * (len(ks) + 1)))
    axes = fig.subplots(len(ks) + 1, 1, sharex=True)
    for j, k in enumerate(ks):
        ax = axes[j]
        p = np.array([r[1]["p_safe"][j] for r in rows])
        lo = np.array([r[1]["lower"][j] for r in rows])
        hi = np.array([r[1]["upper"][j] for r in rows])
        ax.fill_between(t, lo, hi, alpha=0.3, label="interval")
        ax.plot(t, p, lw=1.2, label="P(safe)")
        ok = known[:, j]
        ax.plot(t[ok], y[ok, j], "k.", ms=2, label=f"safe at t+{k}")
        al = np.array([r[1]["alarm"][j] for r in rows])
        ax.plot(t[al], np.zeros(al.sum()) - 0.05, "r|", ms=8, label="alarm")
        ax.set(ylim=(-0.1, 1.05), ylabel=f"k={k}")
    # one legend above the plots, where it hides no alarm and no outcome
    axes[0].legend(loc="lower left", bbox_to_anchor=(0, 1.0), fontsize=7, ncol=4,
                   frameon=False)
    ax = axes[-1]
    ax.plot(np.arange(len(safe)), safe, "k-", lw=1, label="safe now")
    moved = np.array([bool(r[1].get("mount_moved", False)) for r in rows])
    if moved.any():
        ax.plot(t[moved], np.full(moved.sum(), 0.5), "c|", ms=6, label="camera moved")
    handles = ax.get_legend_handles_labels()
    if "shift_score" in rows[0][1]:
        s = np.array([float(r[1]["shift_score"]) for r in rows])
        flagged = np.array([bool(r[1].get("shifted", False)) for r in rows])
        ax2 = ax.twinx()
        ax2.plot(t, s, "m-", lw=1, label="shift score")
        ax2.plot(t[flagged], s[flagged], "mx", ms=4, label="flagged as shifted")
        ax2.set_ylabel("shift score")
        more = ax2.get_legend_handles_labels()
        handles = (handles[0] + more[0], handles[1] + more[1])
    ax.legend(*handles, loc="lower left", bbox_to_anchor=(0, 1.0), fontsize=7, ncol=3,
              frameon=False)
    ax.set(xlabel="step", ylabel="safe")
    fig.suptitle(f"{name}: monitor replay")
    fig.tight_layout()
    fig.savefig(path, dpi=80)

