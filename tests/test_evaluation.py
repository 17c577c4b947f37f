"""The episode-level metrics on hand-made streams whose answers are counted by hand."""

import numpy as np
import pytest

from safepred.evaluation import (
    Drive,
    drive_counts,
    episode_metrics,
    episode_table,
    incidents,
    leads_by_onset,
    windows_to_drives,
)


def stream(n: int, ones=()) -> np.ndarray:
    x = np.zeros(n, bool)
    x[list(ones)] = True
    return x


def test_an_incident_is_an_entry_into_unsafe_or_a_failure_end_while_safe():
    assert incidents(stream(10, [3, 4, 8]), False).tolist() == [3, 8]
    assert incidents(stream(10, [0, 1]), False).tolist() == [0]
    assert incidents(stream(5), True).tolist() == [5]  # failed on the step after the last
    assert incidents(stream(5, [4]), True).tolist() == [4]  # the same incident, entered at 4
    assert incidents(stream(5), False).tolist() == []


def test_warned_lead_nuisance_and_toggles_of_one_drive():
    """20 steps, answered from 2; unsafe from 12 to 14, safe after. k = 5: the alarm at
    9, 10 (warning of 12: earliest within 7..11 is 9, lead 3), and one at 3 with nothing
    unsafe in 3..8 (a nuisance); the alarm at 16 sees nothing unsafe in 16..20 but the
    episode was censored at 19, so it is not counted."""
    answered = stream(20, range(2, 20))
    unsafe = stream(20, [12, 13, 14])
    alarm = stream(20, [3, 9, 10, 16])
    r = drive_counts(alarm, answered, unsafe, False, 5)
    assert r["incidents"] == 1 and r["leads"] == [3]
    assert r["nuisance"] == 1
    assert r["toggles"] == 6  # on at 3, off 4, on 9, off 11, on 16, off 17
    assert r["steps"] == 18 and not r["good"] and not r["interrupted"]
    # an alarm while warming up (not answered) neither warns nor annoys
    r = drive_counts(stream(20, [0, 1]), answered, unsafe, False, 5)
    assert r["leads"] == [] and r["nuisance"] == 0 and r["incidents"] == 1


def test_leads_by_onset_group_incidents_by_the_step_they_came():
    """Two drives answered from step 3, k = 10: one enters unsafe at 8 (warned from 5, lead
    3: no more than answered) and at 40 (not warned), the other at 30 (warned from 20, lead
    10)."""
    first = Drive.answering(stream(50, [5, 6, 7])[3:, None], np.arange(3, 50),
                            stream(50, [8, 9, 40, 41]), False)
    second = Drive.answering(stream(50, range(20, 30))[3:, None], np.arange(3, 50),
                             stream(50, [30]), False)
    r = drive_counts(first.alarm[:, 0], first.answered, first.unsafe, False, 10)
    assert r["onsets"] == [8, 40] and r["lead_of"] == [3, 0] and r["leads"] == [3]
    early, late = leads_by_onset([first, second], 0, 10, [20])
    assert (early["from"], early["to"], early["incidents"], early["warned"]) == (0, 20, 1, 1.0)
    assert early["lead_median"] == 3
    assert (late["from"], late["incidents"], late["warned"], late["lead_median"]) == \
        (20, 2, 0.5, 10)
    assert late["to"] == np.inf
    # no incident in a group: nothing to share
    assert np.isnan(leads_by_onset([second], None, 10, [5, 10])[0]["warned"])


def test_a_failure_end_is_absorbing_and_an_incident_before_any_answer_is_left_out():
    # failed after step 9: the alarm at 7 looks at 7..10 (10 is past the end: unsafe)
    r = drive_counts(stream(10, [7]), stream(10, range(3, 10)), stream(10), True, 3)
    assert r["incidents"] == 1 and r["leads"] == [3] and r["nuisance"] == 0
    # unsafe from step 1, before the first answer at 3: nothing the monitor could warn of
    r = drive_counts(stream(10), stream(10, range(3, 10)), stream(10, [1, 2]), False, 3)
    assert r["incidents"] == 0


def test_good_runs_interrupted_over_drives_and_the_alarm_as_served():
    """Three drives, horizons 2 and 4: two good runs (one alarmed at k = 4 only), one
    with a failure end warned 3 steps ahead at k = 4, 1 ahead at k = 2."""
    t = 10
    ans = stream(t, range(t))
    good_quiet = Drive(np.zeros((t, 2), bool), ans, stream(t), False)
    alarmed = np.zeros((t, 2), bool)
    alarmed[2, 1] = True
    good_alarmed = Drive(alarmed, ans, stream(t), False)
    failing = np.zeros((t, 2), bool)
    failing[9, 0] = True
    failing[7:, 1] = True
    crash = Drive(failing, ans, stream(t), True)
    m = episode_metrics([good_quiet, good_alarmed, crash], [2, 4], fps=10.0)
    assert m["episodes/drives"] == 3
    assert m["episodes/good_runs_k2"] == 2 and m["episodes/interrupted_k2"] == 0
    assert m["episodes/interrupted_k4"] == 0.5 and m["episodes/interrupted_any"] == 0.5
    assert m["episodes/warned_k2"] == 1 and m["episodes/lead_median_k2"] == 1
    assert m["episodes/lead_median_k4"] == 3 and m["episodes/lead_median_seconds_k4"] == 0.3
    assert m["episodes/lead_median_any"] == 3  # the served alarm: any horizon, read at k = 4
    # the alarm at step 2 of the good run at k = 4 rang for nothing: 1 of 30 steps
    assert m["episodes/nuisance_per_1000_k4"] == pytest.approx(1000 / 30)
    assert m["episodes/nuisance_per_minute_k4"] == pytest.approx(1000 / 30 * 10 * 60 / 1000)
    assert np.isnan(episode_metrics([good_quiet], [2])["episodes/warned_k2"])


def test_windows_become_drives_at_the_steps_they_answered():
    alarm = np.array([[True], [False], [True]])
    drives = windows_to_drives(alarm, np.array([4, 4, 7]), np.array([1, 2, 1]),
                               {4: (stream(3, [2]), False), 7: (stream(2), True)})
    assert [d.answered.tolist() for d in drives] == [[False, True, True], [False, True]]
    assert drives[0].alarm[:, 0].tolist() == [False, True, False]
    assert drives[1].failure_end and drives[0].unsafe.tolist() == [False, False, True]


def test_a_block_of_an_episode_is_a_drive_of_its_own():
    """Two test blocks of one episode (steps 10-19 and 80-99): the unsafe stretch at 50-54
    lies between them, where nothing was answered, so neither block counts it; the first
    block is a good run (nothing unsafe over 10-19), the second is not (unsafe at 90)."""
    n = 100
    unsafe = stream(n, [50, 51, 52, 53, 54, 90])
    alarm = np.zeros((n, 1), bool)
    alarm[85, 0] = True  # warns of 90, 5 ahead
    ends = np.array([*range(10, 20), *range(80, 100)])
    unit = np.array([0] * 10 + [1] * 20)
    drives = windows_to_drives(alarm[ends], np.zeros(len(ends), int), ends,
                               {0: (unsafe, False)}, unit)
    assert len(drives) == 2
    first, second = (drive_counts(d.alarm[:, 0], d.answered, d.unsafe, d.failure_end, 5)
                     for d in drives)
    assert first["incidents"] == 0 and first["good"] and not first["interrupted"]
    assert second["incidents"] == 1 and second["leads"] == [5] and not second["good"]
    assert episode_metrics(drives, [5])["episodes/warned_k5"] == 1.0


def test_the_episode_table_prints_what_the_metrics_say():
    t = 10
    crash = np.zeros((t, 1), bool)
    crash[8, 0] = True
    m = episode_metrics([Drive(crash, stream(t, range(t)), stream(t), True)], [3])
    table = episode_table(m, [3])
    assert table.startswith("1 drives") and "| k3 | 1 | 1.000 | 2 (2) | – of 0 |" in table
    assert episode_table({}, [3]) == ""


def test_a_pools_scores_are_cached_once_and_read_back_as_scored(tmp_path, monkeypatch):
    """``cached_scores``: the first call scores the store and writes the .npz, the second
    reads the same numbers without scoring; the per-window reason (text) is not kept."""
    import safepred.evaluation as evaluation
    from safepred.data.store import Episode, EpisodeStore
    from safepred.evaluation import cached_scores
    from tests.test_monitor import _monitor

    store = EpisodeStore.create(tmp_path / "store", {"image_shape": [16, 16, 3],
                                                      "action_dim": 2})
    rng = np.random.default_rng(0)
    for i in range(3):
        n = 20
        store.write_episode(i, Episode(rng.integers(0, 255, (n, 16, 16, 3), dtype=np.uint8),
                                       rng.uniform(-1, 1, (n, 2)).astype(np.float32),
                                       np.zeros((n, 1), np.float32), np.ones(n, np.uint8),
                                       {"end": "time_limit"}))
    monitor, cache = _monitor(), tmp_path / "pool.npz"
    first = cached_scores(monitor, store, cache, progress=False)
    assert cache.is_file() and "reason" in first
    monkeypatch.setattr(evaluation, "score_store", lambda *a, **k: pytest.fail("scored again"))
    again = cached_scores(monitor, store, cache)
    assert set(again) == set(first) - {"reason"}
    for key, value in again.items():
        assert np.array_equal(value, first[key]), key


def test_a_pool_s_drives_are_its_windows_judged_against_each_episode_s_truth():
    """``pool_drives``: the windows of each episode end at its last steps, as
    ``score_store`` gives them; the same drives as ``windows_to_drives`` told those ends."""
    from safepred.evaluation import pool_drives, windows_to_drives

    truths = {0: (np.array([0, 0, 0, 1, 1], bool), True), 1: (np.zeros(4, bool), False)}
    episode = np.array([0, 0, 0, 1, 1])  # windows of length 3 end at steps 2..4 and 2..3
    end = np.array([2, 3, 4, 2, 3])
    alarm = np.array([[0], [1], [1], [0], [1]], bool)
    got, want = pool_drives({"episode": episode}, alarm, truths), \
        windows_to_drives(alarm, episode, end, truths)
    assert len(got) == len(want) == 2
    for a, b in zip(got, want, strict=True):
        assert np.array_equal(a.alarm, b.alarm) and np.array_equal(a.answered, b.answered)
        assert np.array_equal(a.unsafe, b.unsafe) and a.failure_end == b.failure_end
    assert len(pool_drives({"episode": episode}, alarm, truths, eps=[1])) == 1
