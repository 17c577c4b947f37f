"""The state oracle: how well the future is predicted from the simulator's true state.

A privileged classifier, never a deployable model: the simulators record each step's true
state, and a gradient-boosted classifier (scikit-learn's histogram gradient boosting,
classes weighed 1:1, as the pixel predictors are trained) given the last m true states and
actions of a window is fitted per horizon on the windows of the train split, then scores
the test split's windows, the very windows the pixel model's ``test/*`` metrics count.
The fit logs its metrics as ``oracle/*`` beside the pixel model's; the sweep table sets
them in a row of their own.

The oracle is a ceiling only where the recorded state is the whole Markov state: on
CartPole (cart position and velocity, pole angle and angular velocity) it is. Donkey's
recorded numbers (pose, speed, cross-track error, steering) and CarRacing's pose and
speed do not show the road ahead, which the frames do; on one fixed track the classifier
can only learn it from the poses of the windows it is fitted on.

``drive_ceiling`` asks the same of a replay's drives (``safepred replay --oracle true``):
the oracle is fitted and scored on the drives themselves, cross-fitted by drive, so it
has seen how the controller drives there (under a new palette, say), which a monitor
fitted on other drives has not. It is a reference, not a bound: what gradient boosting
reads from the window's true states, which the frames can beat where they show more
(the palette the controller reacts to).
"""

from __future__ import annotations

import numpy as np

from safepred.calibration.metrics import (
    auroc,
    brier_score,
    f1_at_fpr,
    f1_score,
    false_positive_rate,
    fpr_at_recall,
)


def window_rows(per_step: list[np.ndarray], episode: np.ndarray, end: np.ndarray,
                window: int) -> np.ndarray:
    """Per window, the rows ``t - window + 1 .. t`` of its episode's ``per_step``, flattened."""
    return np.stack([per_step[e][t - window + 1:t + 1].ravel()
                     for e, t in zip(episode, end, strict=True)])


def window_features(states: list[np.ndarray], actions: list[np.ndarray], episode: np.ndarray,
                    end: np.ndarray, window: int) -> np.ndarray:
    """Per window, its last ``window`` true states and actions, flattened (n, window (S + A))."""
    return np.concatenate([window_rows(states, episode, end, window),
                           window_rows(actions, episode, end, window)], 1).astype(np.float32)


def oracle_scores(dm, seed: int = 0) -> dict[int, tuple[np.ndarray, np.ndarray]] | None:
    """Per horizon, the oracle's P(safe) on the test split's windows with a known label and
    those labels; None when the store records no true state (a real car's tubs).

    Args:
        dm: a set-up ``SequenceDataModule``.
        seed: the classifier's random state.
    """
    dm.setup()
    if dm.state_scale is None:
        return None
    store = dm.store
    eps = [store.load(n) for n in dm.names]
    states = [np.asarray(e.states, np.float32) for e in eps]
    actions = [np.asarray(e.actions, np.float32) for e in eps]
    train, test = dm.datasets["train"], dm.datasets["test"]
    x = [window_features(states, actions, ds.windows.episode[ds.indices],
                         ds.windows.end[ds.indices], ds.windows.window) for ds in (train, test)]
    out = {}
    for j, k in enumerate(train.windows.horizons):
        ok_tr = train.windows.known[train.indices, j]
        ok_te = test.windows.known[test.indices, j]
        y_tr = train.windows.labels[train.indices, j][ok_tr]
        y_te = test.windows.labels[test.indices, j][ok_te].astype(float)
        if not ok_te.any() or len(np.unique(y_tr)) < 2:
            continue
        out[k] = fit_score(x[0][ok_tr], y_tr, x[1][ok_te], seed), y_te
    return out


def fit_score(x_fit: np.ndarray, y_fit: np.ndarray, x_score: np.ndarray, seed: int = 0
              ) -> np.ndarray:
    """The oracle's classifier (histogram gradient boosting, classes weighed 1:1, as the
    pixel predictors are trained) fitted on ``x_fit``, ``y_fit`` (both outcomes present):
    its P(safe) of each row of ``x_score``."""
    from sklearn.ensemble import HistGradientBoostingClassifier

    clf = HistGradientBoostingClassifier(class_weight="balanced", random_state=seed)
    clf.fit(x_fit, y_fit)
    return clf.predict_proba(x_score)[:, list(clf.classes_).index(1)]


def ranking_metrics(p_safe: np.ndarray, y: np.ndarray, threshold: float = 0.5
                    ) -> dict[str, float]:
    """AUROC, F1 and FPR at P(safe) > ``threshold``, FPR at safe recall 0.9, and Brier."""
    return {"auroc": auroc(p_safe, y), "f1": f1_score(y, p_safe > threshold),
            "fpr": false_positive_rate(y, p_safe > threshold),
            "fpr_at_recall90": fpr_at_recall(p_safe, y), "brier": brier_score(p_safe, y)}


def oracle_metrics(dm, seed: int = 0, threshold: float = 0.5) -> dict[str, float]:
    """``oracle/<metric>_k<k>`` of ``ranking_metrics`` per horizon (empty without states)."""
    scores = oracle_scores(dm, seed)
    return {f"oracle/{name}_k{k}": value for k, (p, y) in (scores or {}).items()
            for name, value in ranking_metrics(p, y, threshold).items()}


def drive_ceiling(states: list[np.ndarray], actions: list[np.ndarray], ends: list[np.ndarray],
                  labels: list[np.ndarray], known: list[np.ndarray], window: int,
                  horizons: list[int] | tuple[int, ...], max_fpr: list[float],
                  folds: int = 5, seed: int = 0) -> dict[str, float]:
    """The state oracle on a replay's own drives, cross-fitted by drive: per horizon its
    AUROC (``oracle_auroc_k<k>``) and its best F1 letting at most ``max_fpr[j]`` of the
    unsafe windows pass (``oracle_f1_k<k>``, ``calibration.metrics.f1_at_fpr``), over
    the windows the monitor answered (``ends``) with a known outcome. Empty when there are
    fewer than two drives; nan for a horizon where a fold's other drives hold one outcome
    only (nothing to learn the ranking from).

    Args:
        states, actions: per drive, (T, S) true states and (T, A) actions.
        ends: per drive, the steps its windows end at (each at least ``window - 1``).
        labels, known: per drive, (len(ends), K) outcomes and whether each is known.
        window: steps of state and action per window (the monitor's window).
        horizons: the K horizons, in the labels' column order.
        max_fpr: per horizon, the FPR to compare at (the alarm's measured one).
        folds: drives are dealt to ``folds`` folds (fewer with fewer drives), those with
            an unsafe outcome spread first; each fold is scored by a classifier fitted on
            the others.
        seed: the classifier's random state.
    """
    if len(max_fpr) != len(horizons):
        raise ValueError(f"max_fpr needs one rate per horizon ({len(horizons)}), got "
                         f"{len(max_fpr)}")
    if any(len(t) and int(np.min(t)) < window - 1 for t in ends):
        raise ValueError(f"every window ends at step {window - 1} or later (window {window})")
    n = len(states)
    folds = min(folds, n)
    if folds < 2:
        return {}
    # drives with an unsafe outcome first, dealt in turn: no fold left without any
    unsafe = [bool(((lab == 0) & ok).any()) for lab, ok in zip(labels, known, strict=True)]
    order = sorted(range(n), key=lambda e: not unsafe[e])
    fold_of = np.empty(n, int)
    fold_of[order] = np.arange(n) % folds
    x = [window_features(states, actions, np.full(len(t), e), np.asarray(t), window)
         for e, t in enumerate(ends)]
    fold = np.concatenate([np.full(len(t), fold_of[e]) for e, t in enumerate(ends)])
    x, y, ok = np.concatenate(x), np.concatenate(labels), np.concatenate(known)
    out = {}
    for j, k in enumerate(horizons):
        p = np.full(len(x), np.nan)
        for f in range(folds):
            fit, score = ok[:, j] & (fold != f), ok[:, j] & (fold == f)
            if not score.any():
                continue
            if len(np.unique(y[fit, j])) < 2:  # one outcome only: no ranking to learn
                break
            p[score] = fit_score(x[fit], y[fit, j], x[score], seed)
        m = ok[:, j]
        if np.isnan(p[m]).any():
            out[f"oracle_auroc_k{k}"] = out[f"oracle_f1_k{k}"] = float("nan")
            continue
        out[f"oracle_auroc_k{k}"] = auroc(p[m], y[m, j])
        out[f"oracle_f1_k{k}"] = f1_at_fpr(p[m], y[m, j], max_fpr[j])
    return out
