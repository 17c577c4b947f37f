"""The state-oracle ceiling: how well the future is predicted from the true state.

A privileged classifier, never a deployable model: the simulators record each step's
true state, and a gradient-boosted classifier (scikit-learn's histogram gradient
boosting, classes weighed 1:1) given the last ``window`` true states and actions of a
window is fitted per horizon on the windows of the fit's own train split, then scores
the windows of its test split, the very windows the pixel model's test metrics count.
Beside it, the registered pixel model's raw P(safe) on the same windows (what its
``test/f1_k*`` read: both trained class-balanced, neither calibrated). Per horizon: AUROC,
F1 and FPR at P(safe) > 0.5 (the task's decision rule), Brier score, and the share of the
oracle's margin over chance that the pixel model reaches ((AUROC - 0.5) / (oracle AUROC
- 0.5)).

The oracle is a ceiling only where the recorded state is the whole Markov state: on
CartPole (cart position and velocity, pole angle and angular velocity) it is; on Donkey
the 5 recorded numbers say nothing of the track ahead, which the frames show; on
CarRacing the recorded state is the car's pose and speed, not the road ahead either.

    python benchmarks/oracle.py --config conf/cartpole.yaml \\
        --model models:/safepred-cartpole@champion
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from sklearn.ensemble import HistGradientBoostingClassifier
from torchmetrics.functional.classification import binary_auroc

import safepred
from safepred.calibration.metrics import brier_score, f1_score, false_positive_rate
from safepred.fit import make_cli


def features(states: list[np.ndarray], actions: list[np.ndarray], episode: np.ndarray,
             end: np.ndarray, window: int) -> np.ndarray:
    """Per window, its last ``window`` states and actions, flattened (n, window (S + A))."""
    rows = []
    for e, t in zip(episode, end, strict=True):
        s = states[e][t - window + 1:t + 1]
        a = actions[e][t - window + 1:t + 1]
        rows.append(np.concatenate([s.ravel(), a.ravel()]))
    return np.asarray(rows, np.float32)


def auroc(p: np.ndarray, y: np.ndarray) -> float:
    if y.min() == y.max():
        return float("nan")
    return float(binary_auroc(torch.from_numpy(p.astype(np.float32)),
                              torch.from_numpy(y.astype(np.int64))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--model", default=None, help="the pixel model to set beside it")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    dm = make_cli(["--config", args.config]).datamodule  # the data exist: nothing collected
    dm.setup()
    store = dm.store
    eps = [store.load(n) for n in dm.names]
    states = [np.asarray(e.states, np.float32) for e in eps]
    actions = [np.asarray(e.actions, np.float32) for e in eps]
    if not states[0].size:
        raise SystemExit(f"{store.root} records no true states: the oracle needs a simulator")
    train, test = dm.datasets["train"], dm.datasets["test"]
    w = train.windows
    x_train = features(states, actions, w.episode[train.indices], w.end[train.indices],
                       w.window)
    wt = test.windows
    x_test = features(states, actions, wt.episode[test.indices], wt.end[test.indices],
                      wt.window)
    pixel = None
    if args.model:
        monitor = safepred.load(args.model)
        raw = {}
        for e in np.unique(wt.episode[test.indices]):
            ep = eps[e]
            out = monitor.predict_episode(np.asarray(ep.images), np.asarray(ep.actions))
            raw[e] = out["raw"]
        pixel = np.stack([raw[e][t - monitor.window + 1] for e, t in
                          zip(wt.episode[test.indices], wt.end[test.indices], strict=True)])
    print(f"{len(np.unique(w.episode[train.indices]))} train episodes "
          f"({len(x_train)} windows), {len(np.unique(wt.episode[test.indices]))} test "
          f"episodes; state {states[0].shape[1]} numbers, action {actions[0].shape[1]}")
    print("| k | test windows (unsafe) | oracle AUROC | F1 | FPR | Brier | pixel AUROC | F1 "
          "| FPR | Brier | share of the oracle's margin |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for j, k in enumerate(w.horizons):
        ok_tr = w.known[train.indices, j]
        ok_te = wt.known[test.indices, j]
        y_tr = w.labels[train.indices, j][ok_tr]
        y_te = wt.labels[test.indices, j][ok_te].astype(float)
        clf = HistGradientBoostingClassifier(class_weight="balanced", random_state=args.seed)
        clf.fit(x_train[ok_tr], y_tr)
        p = clf.predict_proba(x_test[ok_te])[:, list(clf.classes_).index(1)]
        a = auroc(p, y_te)
        row = (f"| {k} | {int(ok_te.sum())} ({1 - y_te.mean():.2f}) | {a:.3f} | "
               f"{f1_score(y_te, p > 0.5):.3f} | {false_positive_rate(y_te, p > 0.5):.3f} | "
               f"{brier_score(p, y_te):.3f} |")
        if pixel is not None:
            q = pixel[ok_te, j]
            b = auroc(q, y_te)
            row += (f" {b:.3f} | {f1_score(y_te, q > 0.5):.3f} | "
                    f"{false_positive_rate(y_te, q > 0.5):.3f} | {brier_score(q, y_te):.3f} | "
                    f"{(b - 0.5) / (a - 0.5):.2f} |")
        else:
            row += " | | | | |"
        print(row)


if __name__ == "__main__":
    main()
