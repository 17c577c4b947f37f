"""The episode-level alarm over repeated cal draws of fresh drives (issue: the alarm a
person on the car asks for).

    python benchmarks/episode_alarm.py --config conf/donkey.yaml \\
        --model models:/safepred-donkey@champion --episodes 500 --seed 31 --draws 40

A pool of fresh drives, collected with a seed nothing was fitted or chosen on by the
controller whose safety is predicted, is scored once by the registered model (its
calibrated chance over each whole drive, ``score_store``). ``--draws`` times, a cal split of
the config's cal size is drawn from the pool's drives; each policy is fitted on it exactly
as the fit fits it (``Alarm.fit`` on the drawn windows: ``monitor.interrupted_runs`` on
the incident-free drives, with each ``--debounce``), and the rest of the pool is served
that alarm as a monitor serves it (debounced over the drive; a window outside the valid
domain an alarm at once): incidents warned and how early, good runs interrupted,
nuisance alarms and toggles (``evaluation.episode_metrics``). Printed per policy: the mean
over draws, and the guarantee's miss rate, the share of draws whose interrupted share of
the rest exceeds the set rate beyond binomial noise (a one-sided 95 % Clopper-Pearson
test of that draw's good runs), which should be at most about 5 %, and in brackets the
share of draws whose interrupted share is above the rate at all (what
``--confidence c``, ``monitor.interrupted_confidence``, bounds by 1 - c over the draws,
beside the served drives' own noise). The registered model's own alarm, as served, is the
first row (on the whole pool). Then, per policy, the alarm as served grouped by the step of
the drive at which each incident came (``--onsets``, ``evaluation.leads_by_onset``): an
incident soon after the start can be warned no earlier than the frames show it coming.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.stats import beta as beta_dist
from tqdm.auto import tqdm

import safepred
from safepred.calibration.alarm import Alarm, Debounce, MonitorConfig
from safepred.collect import config_from_args
from safepred.collection import collect, share_controller
from safepred.evaluation import (
    cached_scores,
    episode_metrics,
    leads_by_onset,
    pool_drives,
    served,
    store_truths,
)

KEYS = ("warned", "lead_median", "lead_p10", "interrupted", "nuisance_per_1000",
        "toggles_per_1000")


def exceeds(k: int, n: int, rate: float) -> bool:
    """Whether ``k`` interrupted of ``n`` good runs is above ``rate`` beyond binomial noise
    (the one-sided 95 % lower Clopper-Pearson end above the rate)."""
    return k > 0 and float(beta_dist.ppf(0.05, k, n - k + 1)) > rate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--model", required=True)
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--seed", type=int, default=31)
    ap.add_argument("--draws", type=int, default=40)
    ap.add_argument("--cal", type=int, default=201, help="cal drives per draw (the config's)")
    ap.add_argument("--rates", type=float, nargs="*", default=[0.05])
    ap.add_argument("--debounce", nargs="*", default=["none", "2,3", "3,5"],
                    help="n,m pairs (none: every step on its own)")
    ap.add_argument("--clear_after", type=int, default=5)
    ap.add_argument("--confidence", nargs="*", default=["none"],
                    help="monitor.interrupted_confidence values (none: the marginal rule)")
    ap.add_argument("--horizons", nargs="*", default=["all"],
                    help="the horizons whose alarm is served, comma-separated (all: every one)")
    ap.add_argument("--onsets", type=int, nargs="*", default=[40, 60],
                    help="steps of the drive that group its incidents for the lead of the "
                         "alarm as served, read at the first horizon (none: no grouping)")
    ap.add_argument("--scores", default=None, help="an .npz cache of the pool's scores")
    ap.add_argument("--out", default=None, help="the rows as JSON")
    args = ap.parse_args()
    base = config_from_args(["--config", args.config])
    pool_cfg = base.plain(root=f"{base.root}-alarm-seed{args.seed}", seed=args.seed,
                          episodes=args.episodes, max_steps=base.eval_steps)
    share_controller(base, pool_cfg)
    store = collect(pool_cfg)
    monitor = safepred.load(args.model)
    pool = cached_scores(monitor, store, args.scores)
    truths = store_truths(store)
    ks = list(monitor.horizons)
    eps = np.unique(pool["episode"])
    fps = base.frame_rate()
    ood = np.asarray(pool.get("out_of_domain", np.zeros(len(pool["p_safe"]), bool)), bool)
    rows = []
    own = episode_metrics(pool_drives(pool, pool["alarm"].astype(bool), truths, eps), ks, fps)
    rows.append({"policy": "the registered model's alarm (whole pool)", "draws": 0,
                 **{f"{key}_{s}": own[f"episodes/{key}_{s}"] for key in KEYS
                    for s in [*(f"k{k}" for k in ks), "any"]},
                 "good_runs": own["episodes/good_runs_any"]})
    rng = np.random.default_rng(args.seed)
    picks = [rng.choice(eps, size=args.cal, replace=False) for _ in range(args.draws)]
    ends = np.concatenate([np.arange((pool["episode"] == e).sum()) for e in eps])
    for rate, spec, chosen, conf in [(r, d, h, c) for r in args.rates for d in args.debounce
                                     for h in args.horizons for c in args.confidence]:
        if True:
            confidence = None if conf == "none" else float(conf)
            debounce = None if spec == "none" else [int(v) for v in spec.split(",")]
            clear = 1 if debounce is None else args.clear_after
            served_ks = None if chosen == "all" else [int(v) for v in chosen.split(",")]
            config = MonitorConfig(interrupted_runs=rate, debounce=debounce, clear_after=clear,
                                   alarm_horizons=served_ks, interrupted_confidence=confidence)
            per_draw, misses, over = [], 0, 0
            for cal in tqdm(picks, desc=f"a={rate} debounce={spec}"):
                in_cal = np.isin(pool["episode"], cal)
                alarm = Alarm(config).fit(pool["p_safe"][in_cal], pool["y"][in_cal],
                                          pool["episode"][in_cal], pool["known"][in_cal],
                                          ends[in_cal], ks)
                a = alarm(pool["p_safe"]) | ood[:, None]
                rest = np.setdiff1d(eps, cal)
                drives = served(pool_drives(pool, a, truths, rest),
                                Debounce(debounce, clear))
                m = episode_metrics(drives, ks, fps)
                groups = leads_by_onset(drives, None, ks[0], args.onsets) if args.onsets \
                    else []
                good = int(m["episodes/good_runs_any"])
                stopped = round(m["episodes/interrupted_any"] * good)
                misses += exceeds(stopped, good, rate)
                over += stopped > rate * good
                per_draw.append({**m, "threshold": alarm.thresholds[0], "onsets": groups})
            row = {"policy": f"interrupted_runs {rate}, debounce {spec}"
                             + (f", clear_after {clear}" if debounce else "")
                             + ("" if chosen == "all" else f", horizons {chosen}")
                             + ("" if confidence is None else f", confidence {confidence}"),
                   "draws": args.draws, "miss_rate": misses / args.draws,
                   "over_rate": over / args.draws,
                   "threshold": float(np.mean([d["threshold"] for d in per_draw])),
                   "good_runs": float(np.mean([d["episodes/good_runs_any"] for d in per_draw]))}
            for key in KEYS:
                for s in [*(f"k{k}" for k in ks), "any"]:
                    row[f"{key}_{s}"] = float(np.nanmean([d[f"episodes/{key}_{s}"]
                                                          for d in per_draw]))
            row["onsets"] = [{key: float(np.nanmean([d["onsets"][g][key] for d in per_draw]))
                              for key in per_draw[0]["onsets"][g]}
                             for g in range(len(per_draw[0]["onsets"]))]
            rows.append(row)
    print(f"{len(eps)} fresh drives (seed {args.seed}), model {args.model}; each draw: "
          f"{args.cal} cal drives, the rest served")
    print("| policy | draws | miss rate (over the rate) | good runs | interrupted (any) | "
          "warned (any) | lead median (p10), any | warned k30 | lead k30 | "
          "nuisance / 1,000 (any) | toggles / 1,000 (any) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    first = f"k{ks[0]}"
    for r in rows:
        print(f"| {r['policy']} | {r['draws']} | {r.get('miss_rate', float('nan')):.3f} "
              f"({r.get('over_rate', float('nan')):.3f}) | "
              f"{r['good_runs']:.0f} | {r['interrupted_any']:.3f} | {r['warned_any']:.3f} | "
              f"{r['lead_median_any']:.1f} ({r['lead_p10_any']:.1f}) | "
              f"{r[f'warned_{first}']:.3f} | {r[f'lead_median_{first}']:.1f} | "
              f"{r['nuisance_per_1000_any']:.1f} | {r['toggles_per_1000_any']:.1f} |")
    if args.onsets:
        print(f"\nThe alarm as served, read at k = {ks[0]}, by the step of the drive at which "
              "each incident came (incidents per draw; warned; lead median (p10), steps):")
        for r in rows[1:]:
            cells = [f"steps {g['from']:.0f}-{g['to']:.0f}: {g['incidents']:.0f}; "
                     f"{g['warned']:.3f}; {g['lead_median']:.1f} ({g['lead_p10']:.1f})"
                     for g in r["onsets"]]
            print(f"| {r['policy']} | " + " | ".join(cells) + " |")
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
