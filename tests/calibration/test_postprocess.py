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


def test_with_a_confidence_the_share_holds_in_nearly_every_draw_not_only_on_average():
    """Training-conditional: 150 cal episodes drawn 300 times, each threshold judged on
    3,000 fresh ones. At interrupted_runs 0.1 the marginal rule exceeds 0.1 in about half
    the draws; with interrupted_confidence 0.9 at most 10 % of draws exceed it (within a
    binomial tolerance over the 300 draws), at the price of a lower threshold."""
    from scipy.stats import binom

    from safepred.calibration.alarm import run_rank

    rng = np.random.default_rng(4)
    scores, _, _, good = drives(rng, 3000)
    ringing = scores.reshape(3000, 30, -1).min((1, 2))[good]  # each good drive's lowest
    over = {None: [], 0.9: []}
    for _ in range(300):
        cal = drives(rng, 150)
        for c in over:
            alarm = Alarm(MonitorConfig(interrupted_runs=0.1, interrupted_confidence=c)).fit(
                *cal[:3])
            over[c].append(np.mean(ringing <= alarm.thresholds[0]) > 0.1)
    miss = np.mean(over[0.9])
    assert miss <= binom.ppf(0.999, 300, 0.1) / 300  # at most 10 %, beyond noise
    assert np.mean(over[None]) > 0.3  # the marginal rule misses in many draws
    assert run_rank(100, 0.1, 0.9) < run_rank(100, 0.1) == 10
    assert run_rank(10, 0.1, 0.9) == 0  # too few drives for that confidence
    with pytest.raises(ConfigError, match="interrupted_confidence must be in"):
        MonitorConfig(interrupted_confidence=0.9)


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


def test_the_debounce_raises_after_n_of_m_steps_and_clears_after_r():
    """Hand-made streams with known answers, and the score at which a drive would ring."""
    from safepred.calibration.alarm import Debounce, nth_lowest, ringing_score

    raw = np.array([0, 1, 0, 1, 1, 0, 0, 0, 1, 0, 0, 0], bool)[:, None]
    # 2 of the last 3: raised at steps 3 and 4 (1,0,1 / 0,1,1), held while 2 of 3 hold,
    # cleared after 2 steps in a row without
    want = np.array([0, 0, 0, 1, 1, 1, 1, 0, 0, 0, 0, 0], bool)[:, None]
    assert (Debounce([2, 3], clear_after=2).sequence(raw) == want).all()
    assert (Debounce(None).sequence(raw) == raw).all() and not Debounce(None).active
    live = Debounce([2, 3], clear_after=2)  # a stream in the loop ...
    first = [bool(live(a)[0]) for a in raw[:5]]
    live.sequence(raw[::-1])  # ... is left as it is by a whole drive scored beside it
    assert first + [bool(live(a)[0]) for a in raw[5:]] == want[:, 0].tolist()
    d = Debounce([1, 1], clear_after=3)  # held 3 steps past the last raw alarm
    assert d.sequence(np.array([1, 0, 0, 0, 0], bool)[:, None])[:, 0].tolist() == [
        True, True, True, False, False]
    # the n-th lowest of the last m steps, against brute force; a drive rings at t iff
    # that is at or below the threshold, so the lowest of it is the drive's score
    s = np.random.default_rng(0).random((40, 2))
    got = nth_lowest(s, 2, 4)
    for t in range(40):
        for j in range(2):
            w = np.sort(s[max(0, t - 3):t + 1, j])
            assert got[t, j] == (w[1] if len(w) >= 2 else np.inf)
    assert ringing_score(s, [2, 4]) == got.min() and ringing_score(s) == s.min()
    for thr in (got.min(), np.nextafter(got.min(), -1)):
        rings = Debounce([2, 4]).sequence(s <= thr).any()
        assert rings == (thr >= got.min())
    with pytest.raises(ConfigError, match="debounce must be"):
        MonitorConfig(debounce=[3, 2])
    with pytest.raises(ConfigError, match="clear_after"):
        MonitorConfig(clear_after=0)


def test_the_debounced_alarm_keeps_the_guarantee_and_warns_earlier_at_the_same_rate():
    """With ``debounce`` the threshold is chosen for the alarm as served, so over repeated
    cal draws at most the set share of fresh good runs is interrupted by the debounced
    alarm; a lone dip no longer rings, so the threshold may sit higher."""
    from safepred.calibration.alarm import Debounce, ringing_score

    rng = np.random.default_rng(5)
    fresh = drives(rng, 2000)
    good_eps = [e for e in range(2000) if fresh[3][e]]
    # a fresh good drive is interrupted iff its debounced ringing score is at or below the
    # threshold (checked against the served alarm itself on a few, below)
    ring = np.array([ringing_score(fresh[0][fresh[2] == e], [2, 3]) for e in good_eps])
    rates, plain_t, debounced_t = [], [], []
    for _ in range(100):
        cal = drives(rng, 60)
        ends = np.concatenate([np.arange(30)] * 60)
        alarm = Alarm(MonitorConfig(interrupted_runs=0.1, debounce=[2, 3])).fit(
            *cal[:3], ends=ends)
        debounced_t.append(alarm.thresholds[0])
        plain_t.append(Alarm(MonitorConfig(interrupted_runs=0.1)).fit(*cal[:3]).thresholds[0])
        rates.append(float(np.mean(ring <= alarm.thresholds[0])))
    d = Debounce([2, 3])
    for e, r in zip(good_eps[:50], ring[:50], strict=True):
        assert d.sequence(alarm(fresh[0][fresh[2] == e])).any() == (r <= alarm.thresholds[0])
    se = np.sqrt(0.1 * 0.9 / len(good_eps)) / np.sqrt(len(rates))
    assert np.mean(rates) <= 0.1 + 3 * se
    assert np.mean(rates) > 0.05
    assert np.mean(debounced_t) > np.mean(plain_t)


def test_a_monitor_serves_the_debounced_alarm_in_step_and_over_a_whole_drive(tmp_path):
    """``step`` and ``predict_episode`` serve the same debounced alarm; it survives saving;
    a batch of windows without a drive is answered window by window."""
    import dataclasses

    from safepred.calibration.alarm import Debounce
    from safepred.monitor import SafetyMonitor
    from tests.test_monitor import _encoder_monitor

    base = _encoder_monitor()
    post = base.postprocessor
    post.alarm.config = dataclasses.replace(post.alarm.config, debounce=[2, 3], clear_after=2)
    mon = SafetyMonitor.load(base.save(tmp_path / "m.pt"))
    assert mon.postprocessor.alarm.config.debounce == [2, 3]
    rng = np.random.default_rng(4)
    frames = rng.integers(40, 200, (40, mon.image_size, mon.image_size, 3), dtype=np.uint8)
    actions = rng.uniform(-0.5, 0.5, (40, mon.action_dim)).astype(np.float32)
    whole = mon.predict_episode(frames, actions)
    mon.new_episode()
    stepped = [r["alarm"] for f, a in zip(frames, actions, strict=True)
               if (r := mon.step(f, a))["status"] == "scored"]
    assert (np.array(stepped) == whole["alarm"]).all()
    # the same windows one by one: each its own (the raw per-window alarm)
    m = mon.window
    win = np.stack([frames[t - m + 1:t + 1] for t in range(m - 1, 40)])
    aw = np.stack([actions[t - m + 1:t + 1] for t in range(m - 1, 40)])
    plain = base.predict(win, aw)
    assert (mon.predict(win, aw)["alarm"] == plain["alarm"]).all()
    c = mon.postprocessor.alarm.config
    raw_served = Debounce(c.debounce, c.clear_after).sequence(plain["alarm"]) | \
        plain["out_of_domain"][:, None]
    assert (whole["alarm"] == raw_served).all()



def test_the_alarm_of_chosen_horizons_alone_is_served_and_bounded():
    """``alarm_horizons``: the other horizons' alarm column stays off, the one threshold is
    chosen on the served horizons' scores, and both survive saving."""
    rng = np.random.default_rng(6)
    scores, labels, groups, good = drives(rng, 120)
    scores[:, 1] = np.clip(scores[:, 1] - 0.3, 0, 1)  # a longer horizon: lower chances
    both = Alarm(MonitorConfig(interrupted_runs=0.1)).fit(scores, labels, groups)
    first = Alarm(MonitorConfig(interrupted_runs=0.1, alarm_horizons=[30])).fit(
        scores, labels, groups, horizons=[30, 60])
    assert first.served == [True, False]
    assert first.thresholds[0] > both.thresholds[0]  # k = 60's low chances no longer set it
    assert not first(scores)[:, 1].any()
    post = PostProcessor(monitor=MonitorConfig(interrupted_runs=0.1, alarm_horizons=[30]))
    post.alarm = first
    again = PostProcessor.from_state(post.state())
    assert again.alarm.served == [True, False]
    assert (again(scores)["alarm"] == first(scores)).all()
    with pytest.raises(ConfigError, match="not horizons of the model"):
        Alarm(MonitorConfig(alarm_horizons=[90])).fit(scores, labels, groups, horizons=[30, 60])
    with pytest.raises(ConfigError, match="alarm_horizons must be"):
        MonitorConfig(alarm_horizons=[])
