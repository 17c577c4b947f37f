import numpy as np
import pytest

from safepred.calibration.metrics import (
    auroc,
    f1_at_fpr,
    f1_score,
    false_positive_rate,
    fpr_at_recall,
    score_auroc,
)
from safepred.data.datamodule import SequenceDataModule
from safepred.data.store import Episode, EpisodeStore
from safepred.data.windows import future_labels
from safepred.oracle import drive_ceiling, oracle_metrics, oracle_scores
from tests.data.test_datamodule import _store


def _drifting(path, episodes=40, steps=40, seed=0):
    """Episodes whose true state (a random walk) decides safety: |x| <= 1."""
    store = EpisodeStore.create(path, {"image_shape": [8, 8, 3]})
    rng = np.random.default_rng(seed)
    for e in range(episodes):
        x = np.cumsum(rng.normal(0, 0.25, steps)).astype(np.float32)[:, None]
        store.write_episode(e, Episode(np.zeros((steps, 8, 8, 3), np.uint8),
                                       rng.normal(size=(steps, 1)).astype(np.float32), x,
                                       (np.abs(x[:, 0]) <= 1).astype(np.uint8),
                                       {"end": "time_limit"}))


def test_the_oracle_reads_the_true_state_of_the_test_windows(tmp_path):
    _drifting(tmp_path / "s")
    dm = SequenceDataModule(str(tmp_path / "s"), window=3, horizons=[1, 5])
    scores = oracle_scores(dm)
    test = dm.datasets["test"]
    for j, k in enumerate([1, 5]):
        p, y = scores[k]
        assert len(p) == int(test.windows.known[test.indices, j].sum())  # the test windows
    metrics = oracle_metrics(dm)
    assert metrics["oracle/auroc_k1"] > 0.9 > metrics["oracle/auroc_k5"] > 0.6
    assert set(metrics) == {f"oracle/{m}_k{k}" for k in (1, 5) for m in
                            ("auroc", "f1", "fpr", "fpr_at_recall90", "brier")}


def test_no_true_state_no_oracle(tmp_path):
    _store(tmp_path / "tubs", [30] * 30)  # states all 0, as a real car's tubs record them
    dm = SequenceDataModule(str(tmp_path / "tubs"), window=3, horizons=[1])
    assert oracle_scores(dm) is None and oracle_metrics(dm) == {}


def test_auroc_and_the_fpr_at_a_safe_recall():
    y = np.array([1, 1, 1, 1, 0, 0, 0, 0, 1, 0])
    p = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1, 0.65])
    # 5 safe, 5 unsafe: 19 of the 25 pairs ranked right
    assert auroc(p, y) == pytest.approx((4 * 5 - 1) / 25)
    # recall 0.8 of the safe (4 of 5) needs threshold 0.6: unsafe 0.65 passes -> 1 of 5
    assert fpr_at_recall(p, y, 0.8) == pytest.approx(0.2)
    assert fpr_at_recall(p, y, 1.0) == pytest.approx(1.0)  # down to 0.1: every unsafe passes
    assert np.isnan(auroc(p, np.ones(10))) and np.isnan(fpr_at_recall(p, np.ones(10)))


def test_score_auroc_ranks_unbounded_scores_that_a_sigmoid_would_tie():
    rng = np.random.default_rng(0)
    normal, shifted = rng.uniform(17, 25, 200), rng.uniform(40, 120, 300)
    scores = np.concatenate([normal, shifted])
    positive = np.r_[np.zeros(200, bool), np.ones(300, bool)]
    assert score_auroc(scores, positive) == 1.0
    assert score_auroc(-scores, positive) == 0.0
    # equals the probability AUROC on scores in [0, 1], ties counted half
    y = np.array([1, 1, 1, 1, 0, 0, 0, 0, 1, 0])
    p = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1, 0.6])
    assert score_auroc(p, y == 1) == pytest.approx(auroc(p, y)) == pytest.approx(19.5 / 25)
    assert np.isnan(score_auroc(p, np.ones(10, bool)))


def test_the_best_f1_at_a_set_fpr():
    y = np.array([1, 1, 1, 1, 0, 0, 0, 0, 1, 0])
    p = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1, 0.65])
    # no unsafe passes: the top 3 only (0.65 is unsafe), F1 = 6 / (3 + 5)
    assert f1_at_fpr(p, y, 0.0) == pytest.approx(6 / 8)
    # one of 5 unsafe may pass: the top 5 (4 safe), F1 = 8 / (5 + 5)
    assert f1_at_fpr(p, y, 0.2) == pytest.approx(8 / 10)
    # any FPR: the best cut anywhere is still the top 5 (all: 10 / (10 + 5))
    assert f1_at_fpr(p, y, 1.0) == pytest.approx(8 / 10)
    tied = np.array([0.5] * 10)  # one cut only, after the whole tie: FPR 1
    assert f1_at_fpr(tied, y, 0.5) == 0.0
    assert np.isnan(f1_at_fpr(p, np.ones(10), 0.1)) and np.isnan(f1_at_fpr(p, y, np.nan))
    assert f1_at_fpr(p, y, np.inf) == f1_at_fpr(p, y, 1.0)  # no limit


def _drives(n=30, steps=60, seed=0, informative=True):
    """Drives whose true state (a random walk) decides safety, |x| <= 1, or (not
    informative) whose recorded state is noise that says nothing of it."""
    rng = np.random.default_rng(seed)
    states, actions, ends, labels, known = [], [], [], [], []
    for _ in range(n):
        x = np.cumsum(rng.normal(0, 0.25, steps)).astype(np.float32)[:, None]
        safe = (np.abs(x[:, 0]) <= 1).astype(np.uint8)
        t = np.arange(2, steps)
        y, ok = future_labels(safe, [1, 5], "at", t, False)
        states.append(x if informative else rng.normal(size=x.shape).astype(np.float32))
        actions.append(rng.normal(size=(steps, 1)).astype(np.float32))
        ends.append(t), labels.append(y), known.append(ok)
    return states, actions, ends, labels, known


def test_the_drive_ceiling_reads_what_the_true_state_says_of_the_drives_own_future():
    """Cross-fitted by drive on the drives themselves: the true state ranks the near future
    almost perfectly and the far one less; a state that says nothing ranks by chance."""
    out = drive_ceiling(*_drives(), window=3, horizons=[1, 5], max_fpr=[0.1, 0.1], folds=3)
    assert set(out) == {f"oracle_{m}_k{k}" for m in ("auroc", "f1") for k in (1, 5)}
    assert out["oracle_auroc_k1"] > 0.95 > out["oracle_auroc_k5"] > 0.7
    assert out["oracle_f1_k1"] > 0.85
    noise = drive_ceiling(*_drives(informative=False), window=3, horizons=[1, 5],
                          max_fpr=[0.1, 0.1], folds=3)
    assert abs(noise["oracle_auroc_k1"] - 0.5) < 0.1 and noise["oracle_f1_k1"] < 0.5
    one = [part[:1] for part in _drives()]
    assert drive_ceiling(*one, window=3, horizons=[1, 5], max_fpr=[0.1, 0.1]) == {}


def test_the_drive_ceiling_is_not_below_a_rule_that_ranks_as_it_does():
    """At the FPR a rule on the same ranking measured (through the float32 metric), the
    best F1 is at least that rule's own."""
    rng = np.random.default_rng(1)
    for _ in range(50):
        y = rng.random(rng.integers(20, 400)) < rng.uniform(0.2, 0.8)
        p = np.clip(y * rng.uniform(0, 0.6) + rng.normal(0.3, 0.25, len(y)), 0, 1)
        rule = p >= rng.uniform(0.2, 0.8)
        fpr = false_positive_rate(y, rule)
        if np.isfinite(fpr):
            assert f1_at_fpr(p, y, fpr) >= f1_score(y, rule) - 1e-6


def test_a_fold_with_one_outcome_to_learn_from_gives_no_ceiling():
    """Unsafe outcomes in too few drives to teach every fold: nan, not a ranking made up
    from a constant; spread over the folds first, they are enough."""
    states, actions, ends, labels, known = _drives(n=10)
    for e in range(10):  # every window safe, but for a few of drives 6 and 8 (k = 1)
        labels[e][:] = 1  # and of drive 8 alone (k = 5)
    labels[6][:5, 0] = labels[8][:5, 0] = labels[8][:5, 1] = 0
    out = drive_ceiling(states, actions, ends, labels, known, window=3, horizons=[1, 5],
                        max_fpr=[0.1, 0.1], folds=2)
    assert np.isfinite(out["oracle_auroc_k1"])  # drives 6 and 8 dealt to the two folds
    assert np.isnan(out["oracle_auroc_k5"]) and np.isnan(out["oracle_f1_k5"])
    with pytest.raises(ValueError, match="one rate per horizon"):
        drive_ceiling(states, actions, ends, labels, known, window=3, horizons=[1, 5],
                      max_fpr=[0.1])
