"""Online intervals (adaptive conformal inference on delayed outcomes) and alarms."""

import math

import numpy as np
import pytest

from safepred.calibration.alarm import Alarm, MonitorConfig
from safepred.calibration.conformal import concali
from safepred.calibration.online import OnlineBounds, OnlineConfig, static_coverage

ALPHA = 0.05


def _stream(rng, n, shift):
    """Scores and outcomes; after the first fifth the true chance falls by ``shift``
    (the world drifted; the predictor did not notice)."""
    g = rng.uniform(0, 1, n)
    p = g.copy()
    p[n // 5:] = np.clip(p[n // 5:] - shift, 0, 1)
    return g, (rng.random(n) < p).astype(float)


def test_online_intervals_recover_coverage_where_static_ones_fail():
    """Over repeated drifting streams: the static bounds' recent gap leaves the interval
    most of the time, the online bounds' only about alpha of the time."""
    static, online = [], []
    for r in range(8):
        rng = np.random.default_rng(r)
        g0 = rng.uniform(0, 1, 4000)
        bounds = concali(g0, (rng.random(4000) < g0).astype(float), ALPHA, q=5, m=100, n=500,
                         seed=r)
        g, y = _stream(rng, 20_000, 0.15)
        ob = OnlineBounds([bounds], config=OnlineConfig(enabled=True, gamma=0.005))
        for gi, yi in zip(g, y, strict=True):
            ob.update(0, gi, yi)
        online.append(1 - ob.misses[0].sum() / ob.resolved[0].sum())
        static.append(np.nanmean(static_coverage(bounds, g, y)))
    tol = 2.5 * math.sqrt(ALPHA * (1 - ALPHA) / len(online))
    assert np.mean(online) >= 1 - ALPHA - tol, online
    assert np.mean(static) < 0.5, static
    ob.reset()
    assert np.allclose(ob.c[0], bounds.bounds) and ob.resolved[0].sum() == 0


def test_the_alarm_threshold_meets_its_fpr_target_on_fresh_data():
    """Fitted on cal windows, the share of fresh unsafe windows passing without an alarm
    stays at the target (a binomial tolerance over repeats)."""
    passed, n_unsafe = 0, 0
    for r in range(20):
        rng = np.random.default_rng(r)

        def draw(n, rng=rng):
            y = (rng.random(n) < 0.6).astype(float)
            g = np.clip(rng.normal(0.35 + 0.4 * y, 0.2), 0, 1)
            return g[:, None], y[:, None]

        alarm = Alarm(MonitorConfig(max_fpr=0.05)).fit(*draw(2000))
        g, y = draw(5000)
        unsafe = y[:, 0] < 0.5
        passed += int((~alarm(g)[unsafe, 0]).sum())
        n_unsafe += int(unsafe.sum())
    rate = passed / n_unsafe
    assert rate <= 0.05 + 2.5 * math.sqrt(0.05 * 0.95 / n_unsafe), rate
    assert rate > 0.03  # not trivially "always alarm"
    default = Alarm(default=0.5)
    assert (default(np.array([[0.4], [0.6]]))[:, 0] == [True, False]).all()


def _drifting(rng, n, shift):
    """Fitted chances p and outcomes whose true chance, after the first fifth, is
    sigmoid(logit(p) + shift): a world the fitted calibration no longer describes."""
    p = rng.uniform(0.02, 0.98, n)
    z = np.log(p / (1 - p))
    z[n // 5:] += shift
    return p, (rng.random(n) < 1 / (1 + np.exp(-z))).astype(float), 1 / (1 + np.exp(-z))


def test_online_recalibration_moves_the_chance_to_the_truth_on_drifting_streams():
    """Over repeated streams with known chances: after the drift the recalibrated chance
    is much closer to the true one than the fitted chance is, and it converges."""
    from safepred.calibration.online import OnlineRecalibration

    before, after = [], []
    for r in range(6):
        rng = np.random.default_rng(10 + r)
        p, y, truth = _drifting(rng, 12_000, 2.0)
        rec = OnlineRecalibration(1, OnlineConfig(enabled=True, recalibrate=True))
        served = np.empty_like(p)
        for i, (pi, yi) in enumerate(zip(p, y, strict=True)):
            served[i] = rec(np.array([[pi]]))[0, 0]
            rec.update(0, pi, yi)
        late = slice(len(p) // 2, None)
        before.append(np.abs(p[late] - truth[late]).mean())
        after.append(np.abs(served[late] - truth[late]).mean())
    assert np.mean(after) < 0.3 * np.mean(before), (before, after)
    assert np.mean(after) < 0.05


def test_without_drift_the_recalibration_stays_near_the_fitted_chance_and_resets():
    from safepred.calibration.online import OnlineRecalibration

    rng = np.random.default_rng(3)
    p, y, truth = _drifting(rng, 8000, 0.0)
    rec = OnlineRecalibration(2, OnlineConfig(enabled=True, recalibrate=True))
    for pi, yi in zip(p, y, strict=True):
        rec.update(0, pi, yi)
    q = rng.uniform(0.05, 0.95, (500, 2))
    assert np.abs(rec(q) - q).max() < 0.06
    assert rec.updates[0] == 8000 and rec.updates[1] == 0
    rec.reset()
    assert np.allclose(rec(q), np.clip(q, 1e-3, 1 - 1e-3)) and not rec.updates.any()


def _shifted_stream(rng, n, drop=3.0):
    """Outcomes (60 % safe) and chances whose logits, informative as before, all fell by
    ``drop`` under a shift: a threshold fitted at 0.5 alarms on most safe windows."""
    y = rng.random(n) < 0.6
    z = rng.normal(np.where(y, 1.5, -1.5), 1.0) - drop
    return 1 / (1 + np.exp(-z)), y


def test_the_tracked_alarm_spends_its_budget_where_the_fitted_threshold_alarms_everywhere():
    """Over repeated shifted streams, outcomes resolved k steps late: the fitted threshold
    lets almost no unsafe window pass but alarms on most safe ones; the tracked one lets
    unsafe windows pass at ``alarm_fpr`` (within its guarantee and a binomial tolerance)
    and, once it has moved, alarms on a fraction of the safe windows."""
    from collections import deque

    from safepred.calibration.online import OnlineAlarm

    config = OnlineConfig(enabled=True, alarm=True, alarm_fpr=0.05, alarm_gamma=0.1)
    k, n, rates, unsafe_total = 10, 12_000, [], 0
    fitted_safe, tracked_safe = [], []
    for r in range(6):
        rng = np.random.default_rng(30 + r)
        g, y = _shifted_stream(rng, n)
        alarm = OnlineAlarm([0.5], [k], config)
        waiting: deque = deque()
        raised = np.empty(n, bool)
        for i in range(n):
            raised[i] = alarm(g[i:i + 1, None])[0, 0]
            waiting.append((not raised[i], y[i]))
            if len(waiting) > k:  # the outcome of step i - k is known now
                passed, safe = waiting.popleft()
                if not safe:
                    alarm.update(0, passed)
        rate = alarm.pass_rate()[0]
        assert rate <= alarm.pass_bound()[0]
        rates.append(rate)
        unsafe_total += alarm.unsafe[0]
        late = slice(n // 2, None)
        fitted_safe.append((g[late][y[late]] <= 0.5).mean())
        tracked_safe.append(raised[late][y[late]].mean())
    tol = 2.5 * math.sqrt(0.05 * 0.95 / unsafe_total)
    assert abs(np.mean(rates) - 0.05) <= tol + 0.01, rates  # 0.01: theta's move / (gamma T)
    assert np.mean(fitted_safe) > 0.85, fitted_safe
    assert np.mean(tracked_safe) < 0.5, tracked_safe


def test_the_tracked_alarm_starts_at_and_resets_to_the_fitted_thresholds():
    from safepred.calibration.online import OnlineAlarm

    alarm = OnlineAlarm([0.3, 0.6], [5, 10], OnlineConfig(enabled=True, alarm=True,
                                                          alarm_gamma=0.1))
    assert np.allclose(alarm.thresholds, [0.3, 0.6])
    scores = np.array([[0.29, 0.59], [0.31, 0.61]])
    assert (alarm(scores) == [[True, True], [False, False]]).all()
    assert np.isnan(alarm.pass_rate()).all()
    for _ in range(50):
        alarm.update(1, True)
    assert alarm.thresholds[1] > 0.9 and np.isclose(alarm.thresholds[0], 0.3)
    assert alarm.pass_rate()[1] == 1.0 and alarm.unsafe.tolist() == [0, 50]
    alarm.reset()
    assert np.allclose(alarm.thresholds, [0.3, 0.6]) and not alarm.unsafe.any()


@pytest.mark.parametrize("bad", [{"alarm_fpr": 0.0}, {"alarm_fpr": 1.5}, {"alarm_gamma": 0.0}])
def test_a_bad_alarm_setting_gets_a_clear_error(bad):
    from safepred.errors import ConfigError

    with pytest.raises(ConfigError, match="alarm_fpr must be in"):
        OnlineConfig(enabled=True, alarm=True, **bad)
