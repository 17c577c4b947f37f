"""Online intervals (adaptive conformal inference on delayed outcomes) and alarms."""

import math

import numpy as np

from safepred.calibration.conformal import concali
from safepred.calibration.online import OnlineBounds, OnlineConfig, static_coverage
from safepred.calibration.postprocess import Alarm, MonitorConfig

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
