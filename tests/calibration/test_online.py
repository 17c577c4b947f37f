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
