"""A registered monitor under distribution shift, on fresh episodes nothing was fitted on.

Collects ``--episodes`` fresh episodes of the config's system (a seed of its own, the
config's driving policy, as long as its evaluation episodes) and as many under the
simulator's randomized appearance (``uda.shifted_config``), then scores every window of
them with the registered monitor (each frame encoded once) under each condition:

* ``clean``: the fresh episodes as recorded;
* ``appearance``: the randomized-appearance episodes;
* ``<family>-<severity>``: the clean episodes' frames under a camera degradation
  (``adaptation.corruptions``; the driving is the clean episode's, only the monitor's
  camera degrades). ``TUNING`` families may guide a choice; ``HELD_OUT`` ones are listed
  apart and nothing is ever chosen on them.

Per condition and horizon: AUROC of P(safe), F1 and FPR of the served safe label (a
window outside the valid input domain is never safe), of the model's own label
(P(safe) > 0.5) and of the alarm (safe = no alarm; the alarm as the model serves it and under each
``monitor.when_shifted`` policy), ECE, the share of windows flagged shifted, the valid
bound's per-bin coverage (M of N resamples per bin, as in ``coverage.py``: bins below
1 - alpha of those with windows) and the window-weighted mean bound. Then the paper's
Normal / OOD / Mix table (label F1 and FPR; OOD: the randomized appearance). Writes the
rows as JSON and a figure of F1 / FPR / ECE against severity. ``--executor ray`` scores
each condition as a Ray task (the model loaded where it runs; the same rows).

    python benchmarks/shift.py --config conf/donkey.yaml \\
        --model models:/safepred-donkey@champion --episodes 100 --seed 21
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch
from torchmetrics.functional.classification import binary_auroc
from tqdm.auto import tqdm

import safepred
from safepred.adaptation.corruptions import HELD_OUT, SEVERITIES, TUNING, corrupt
from safepred.calibration.alarm import WHEN_SHIFTED
from safepred.calibration.conformal import empirical_coverage
from safepred.calibration.metrics import ece, f1_score, false_positive_rate
from safepred.collect import config_from_args
from safepred.collection import collect, share_controller
from safepred.evaluation import score_store
from safepred.uda import shifted_config


def auroc(p: np.ndarray, y: np.ndarray) -> float:
    """AUROC of P(safe) for the safe outcome (nan with one class only)."""
    if y.min() == y.max():
        return float("nan")
    return float(binary_auroc(torch.from_numpy(p), torch.from_numpy(y.astype(np.int64))))


def score_condition(monitor, store, condition: str, seed: int) -> list[dict[str, np.ndarray]]:
    """Per horizon, the p_safe, lower, safe label, alarm, shifted and out-of-domain flags,
    label and episode of every known window of ``store`` under ``condition``."""
    family, severity = (condition.rsplit("-", 1) + [None])[:2] \
        if condition not in ("clean", "appearance") else (None, None)
    images = None if family is None else \
        (lambda frames, e: corrupt(frames, family, int(severity), seed=seed * 100003 + e,
                                   aspect=monitor.postprocessor.camera_aspect))
    s = score_store(monitor, store, images)
    n = len(s["episode"])
    shifted = s.get("shifted", np.zeros(n, bool))
    ood = s.get("out_of_domain", np.zeros(n, bool))
    cols = []
    for j in range(len(monitor.horizons)):
        ok = s["known"][:, j]
        cols.append({"p": s["p_safe"][ok, j], "lower": s["lower"][ok, j],
                     "safe": s["safe"][ok, j].astype(bool), "alarm": s["alarm"][ok, j],
                     "shifted": shifted[ok], "ood": ood[ok], "y": s["y"][ok, j].astype(float),
                     "ep": s["episode"][ok]})
    return cols


def metrics(monitor, j: int, c: dict[str, np.ndarray]) -> dict[str, float]:
    """One condition's numbers at horizon column ``j`` (see the module docstring)."""
    p, y = c["p"], c["y"]
    row = {"windows": int(len(y)), "episodes": int(len(np.unique(c["ep"]))),
           "unsafe": float(1 - y.mean()), "auroc": auroc(p, y),
           "f1": f1_score(y, c["safe"]), "fpr": false_positive_rate(y, c["safe"]),
           "model_f1": f1_score(y, p > monitor.postprocessor.threshold),
           "model_fpr": false_positive_rate(y, p > monitor.postprocessor.threshold),
           "ece": ece(p, y), "shifted": float(c["shifted"].mean()),
           "out_of_domain": float(c["ood"].mean())}
    # the served alarm already applies the model's own when_shifted: each policy is
    # applied afresh to the plain alarm (with the input domain's), as it would be served
    one = _column_alarm(monitor.postprocessor.alarm, j)
    plain = one((c["p"] if one.config.on == "p_safe" else c["lower"])[:, None])
    plain[c["ood"]] = True
    for policy in WHEN_SHIFTED:
        served = one.when_shifted(plain, c["lower"][:, None], c["shifted"], policy)[:, 0]
        row[f"alarm_f1_{policy}"] = f1_score(y, ~served)
        row[f"alarm_fpr_{policy}"] = false_positive_rate(y, ~served)
    if monitor.bounds:
        b = monitor.bounds[j]
        per_bin = empirical_coverage(b, p, y, seed=100 + j)["per_bin"]
        seen = np.isfinite(per_bin)
        row["bins_below"] = int(np.sum(per_bin[seen] < 1 - b.alpha))
        row["bins_seen"] = int(seen.sum())
        row["coverage_min_bin"] = float(per_bin[seen].min()) if seen.any() else float("nan")
        row["mean_bound"] = float(b.bounds[b.bin_of(p)].mean())
    return row


def _column_alarm(alarm, j: int):
    """The alarm of horizon column ``j`` alone (its threshold), to apply a policy to one
    column."""
    from safepred.calibration.alarm import Alarm

    one = Alarm(alarm.config, alarm.default)
    one.thresholds = [alarm.thresholds[j]] if alarm.fitted else []
    return one


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--model", required=True)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--families", nargs="+", default=list(TUNING + HELD_OUT))
    ap.add_argument("--severities", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--out", default="shift_benchmark.json")
    ap.add_argument("--figure", default="shift_benchmark.png")
    ap.add_argument("--executor", choices=["local", "ray"], default="local",
                    help="where the conditions are scored: here, or one Ray task each "
                         "(pip install safepred[ray]); the same rows either way")
    ap.add_argument("--ray_address", default=None,
                    help="the Ray cluster (auto, ray://host:10001; default: this machine)")
    args = ap.parse_args()
    bad = [f for f in args.families if f not in SEVERITIES]
    if bad:
        ap.error(f"unknown families {bad}; choose from {list(SEVERITIES)}")
    base = config_from_args(["--config", args.config])
    fresh = base.plain(root=f"{base.root}-shift-seed{args.seed}", seed=args.seed,
                       episodes=args.episodes, max_steps=base.eval_steps)
    share_controller(base, fresh)
    clean = collect(fresh)
    look = dataclasses.replace(shifted_config(fresh, args.episodes),
                               root=f"{base.root}-shift-seed{args.seed}-appearance")
    share_controller(base, look)
    appearance = collect(look)
    monitor = safepred.load(args.model)
    conditions = ["clean", "appearance"] + [f"{f}-{s}" for f in args.families
                                            for s in args.severities]
    roots = {"clean": str(Path(clean.root).resolve()),
             "appearance": str(Path(appearance.root).resolve())}
    done: dict[str, tuple[list[dict], list]] = {}
    if args.executor == "ray":
        from safepred.cluster import tasks

        bar = tqdm(total=len(conditions), desc="shift on Ray", unit="condition")
        for i, result, error in tasks(condition_rows, [(c,) for c in conditions],
                                      args.ray_address, shared=(args.model, roots, args.seed),
                                      by_value=True):
            if error is not None:
                raise SystemExit(f"condition {conditions[i]} failed on the Ray cluster: {error}")
            done[conditions[i]] = result
            bar.update()
        bar.close()
    else:
        for cond in tqdm(conditions, desc="shift", unit="condition"):
            done[cond] = condition_rows(monitor, roots, args.seed, cond)
    rows = [r for cond in conditions for r in done[cond][0]]
    pooled = {cond: done[cond][1] for cond in ("clean", "appearance")}
    Path(args.out).write_text(json.dumps({"model": args.model, "seed": args.seed,
                                          "episodes": args.episodes, "rows": rows}, indent=1))
    print(f"{len(clean)} fresh episodes (seed {args.seed}) and {len(appearance)} under the "
          f"randomized appearance, up to {fresh.max_steps} steps; model {args.model}; "
          f"policy served: {monitor.postprocessor.alarm.config.when_shifted}")
    print("\n| condition | group | k | AUROC | F1 / FPR | model F1 / FPR | ECE | "
          "alarm F1 keep / alarm / "
          "lower | alarm FPR keep / alarm / lower | shifted | outside domain | "
          "bins below (seen) | mean bound |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['condition']} | {r['group']} | {r['k']} | {r['auroc']:.3f} | "
              f"{r['f1']:.3f} / {r['fpr']:.3f} | {r['model_f1']:.3f} / {r['model_fpr']:.3f} | "
              f"{r['ece']:.3f} | "
              f"{r['alarm_f1_keep']:.3f} / {r['alarm_f1_alarm']:.3f} / "
              f"{r['alarm_f1_lower']:.3f} | {r['alarm_fpr_keep']:.3f} / "
              f"{r['alarm_fpr_alarm']:.3f} / {r['alarm_fpr_lower']:.3f} | "
              f"{r['shifted']:.2f} | {r['out_of_domain']:.2f} | "
              f"{r.get('bins_below', 0)} ({r.get('bins_seen', 0)}) | "
              f"{r.get('mean_bound', float('nan')):.3f} |")
    print("\nNormal / OOD / Mix (the served label's F1 / FPR; OOD: the randomized appearance)")
    print("| k | Normal F1 | Normal FPR | OOD F1 | OOD FPR | Mix F1 | Mix FPR |")
    print("|---|---|---|---|---|---|---|")
    for j, k in enumerate(monitor.horizons):
        parts = {"normal": pooled["clean"][j], "ood": pooled["appearance"][j]}
        parts["mix"] = {key: np.concatenate([parts["normal"][key], parts["ood"][key]])
                        for key in ("safe", "y")}
        cells = [f"{f1_score(c['y'], c['safe']):.3f} | "
                 f"{false_positive_rate(c['y'], c['safe']):.3f}" for c in parts.values()]
        print(f"| {k} | " + " | ".join(cells) + " |")
    _figure(rows, monitor.horizons, args.families, args.severities, args.figure)
    print(f"\nrows: {args.out}; figure: {args.figure}")


def condition_rows(monitor, roots: dict[str, str], seed: int, cond: str
                   ) -> tuple[list[dict], list[dict[str, np.ndarray]]]:
    """One condition's rows per horizon and its scored windows (``score_condition``), of
    the clean or the randomized-appearance store; ``monitor`` may be a model URI (a Ray
    task loads it where it runs)."""
    from safepred.data.store import EpisodeStore

    if isinstance(monitor, str):
        monitor = safepred.load(monitor)
    store = EpisodeStore.open(roots["appearance" if cond == "appearance" else "clean"])
    cols = score_condition(monitor, store, cond, seed)
    family = cond.rsplit("-", 1)[0]
    group = "held-out" if family in HELD_OUT else "tuning" if family in TUNING else cond
    rows = [{"condition": cond, "group": group, "k": k, **metrics(monitor, j, cols[j])}
            for j, k in enumerate(monitor.horizons)]
    return rows, cols


def _figure(rows, horizons, families, severities, path: str) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.2 * 3, 3.2 * len(horizons)))
    axes = np.atleast_2d(fig.subplots(len(horizons), 3, squeeze=False))
    by = {(r["condition"], r["k"]): r for r in rows}
    for i, k in enumerate(horizons):
        for a, (key, name) in enumerate((("alarm_f1_keep", "alarm F1"),
                                         ("alarm_fpr_keep", "alarm FPR"), ("ece", "ECE"))):
            ax = axes[i, a]
            clean = by[("clean", k)][key]
            for f in families:
                ys = [clean] + [by[(f"{f}-{s}", k)][key] for s in severities]
                ax.plot([0] + list(severities), ys, "o-" if f in TUNING else "s--", label=f)
            ax.axhline(by[("appearance", k)][key], color="k", ls=":", lw=1,
                       label="appearance")
            ax.set(title=f"k={k}: {name}", xlabel="severity (0: clean)")
        axes[i, 0].legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=80)


if __name__ == "__main__":
    main()
