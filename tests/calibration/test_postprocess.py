"""The alarm policy in the terms a user thinks in: at most a share of good runs stopped."""

import numpy as np
import pytest

from safepred.calibration.alarm import Alarm, MonitorConfig
from safepred.calibration.postprocess import PostProcessor
from safepred.errors import ConfigError
from safepred.evaluation import Drive, episode_metrics


def drives(rng, n: int, steps: int = 30, k: int = 2, bad: float = 0.3):
    """``n`` episodes of ``steps`` windows, K = ``k``: a good one's chances drift around
    0.8 (its own level, so episodes differ), a bad one's fall towards 0 before an unsafe
    end. Returns scores (n*steps, K), labels, groups and the good episodes."""
    scores, labels, groups, good = [], [], [], []
    for e in range(n):
        is_bad = rng.random() < bad
        level = rng.uniform(0.6, 0.95)
        p = np.clip(level + rng.normal(0, 0.08, (steps, k)), 0, 1)
        y = np.ones((steps, k))
        if is_bad:
            p[-10:] *= np.linspace(1, 0.05, 10)[:, None]
            y[-6:] = 0
        scores.append(p)
        labels.append(y)
        groups.append(np.full(steps, e))
        good.append(not is_bad)
    return np.concatenate(scores), np.concatenate(labels), np.concatenate(groups), \
        np.array(good)


def interrupted(alarm: Alarm, scores, groups, good) -> float:
    """The share of good episodes with any alarm at any horizon."""
    hit = alarm(scores).any(1)
    return float(np.mean([hit[groups == e].any() for e in np.unique(groups) if good[e]]))


def test_at_most_the_set_share_of_good_runs_sees_an_alarm_over_repeated_draws():
    """60 cal episodes drawn 200 times; each fitted threshold judged on 2,000 fresh ones.
    Split conformal over episodes is a marginal guarantee: the mean interrupted share over
    draws stays at or below 0.1 (within 3 binomial standard errors of the draws' mean),
    and the threshold is not trivially low (it still warns of most bad episodes)."""
    rng = np.random.default_rng(0)
    fresh = drives(rng, 2000)
    rates, warned = [], []
    for _ in range(200):
        cal = drives(rng, 60)
        alarm = Alarm(MonitorConfig(interrupted_runs=0.1)).fit(*cal[:3])
        assert len(set(alarm.thresholds)) == 1  # one threshold for every horizon
        rates.append(interrupted(alarm, fresh[0], fresh[2], fresh[3]))
        hit = alarm(fresh[0]).any(1)
        warned.append(np.mean([hit[fresh[2] == e].any() for e in range(2000)
                               if not fresh[3][e]]))
    good = fresh[3].sum()
    se = np.sqrt(0.1 * 0.9 / good) / np.sqrt(len(rates))
    assert np.mean(rates) <= 0.1 + 3 * se
    assert np.mean(rates) > 0.05  # and not far below it: the bound is tight, not idle
    assert np.mean(warned) > 0.8


def test_the_policy_is_served_saved_and_checked():
    rng = np.random.default_rng(1)
    scores, labels, groups, _ = drives(rng, 80)
    post = PostProcessor(monitor=MonitorConfig(interrupted_runs=0.05))
    post.alarm.fit(scores, labels, groups)
    again = PostProcessor.from_state(post.state())
    assert again.alarm.thresholds == post.alarm.thresholds
    assert again.alarm.config.interrupted_runs == 0.05
    with pytest.raises(ConfigError, match="set one of them"):
        MonitorConfig(interrupted_runs=0.05, max_fpr=0.1)
    with pytest.raises(ConfigError, match=r"interrupted_runs must be in \(0, 1\)"):
        MonitorConfig(interrupted_runs=1.5)
    # too few good episodes for the rate: the default threshold (more alarms), said so
    few = drives(np.random.default_rng(2), 8, bad=0.0)
    with pytest.warns(UserWarning, match="needs at least 19 incident-free cal episodes"):
        alarm = Alarm(MonitorConfig(interrupted_runs=0.05)).fit(*few[:3])
    assert alarm.thresholds == [0.5, 0.5]


def test_the_served_alarm_per_drive_is_what_the_policy_bounds():
    """The episode metrics' interrupted share of the same alarm, on the same drives."""
    rng = np.random.default_rng(3)
    cal = drives(rng, 100)
    alarm = Alarm(MonitorConfig(interrupted_runs=0.1)).fit(*cal[:3])
    scores, labels, groups, good = drives(rng, 300)
    per_drive = []
    for e in range(300):
        rows = groups == e
        a = alarm(scores[rows])
        unsafe = np.zeros(len(a), bool)
        if not good[e]:
            unsafe[-1] = True
        per_drive.append(Drive(a, np.ones(len(a), bool), unsafe, False))
    m = episode_metrics(per_drive, [1, 2])
    assert m["episodes/interrupted_any"] == pytest.approx(
        interrupted(alarm, scores, groups, good))
