import numpy as np
import pytest

from safepred.data.windows import build_windows
from safepred.errors import DataError


def test_labels_at_and_through_horizon():
    safe = np.array([1, 1, 1, 0, 1, 1, 1, 1], np.uint8)
    at = build_windows([safe], window=2, horizons=[1, 2], label="at")
    # censored end (end of recording): windows run to the last step, late labels unknown
    assert at.end.tolist() == [1, 2, 3, 4, 5, 6, 7][:6]
    assert at.labels[:5, 0].tolist() == [1, 0, 1, 1, 1]  # phi(x_{i+1})
    assert at.labels[:5, 1].tolist() == [0, 1, 1, 1, 1]  # phi(x_{i+2})
    assert at.known[:, 0].tolist() == [True] * 6
    assert at.known[:, 1].tolist() == [True] * 5 + [False]
    through = build_windows([safe], window=2, horizons=[2], label="through")
    assert through.labels[:, 0].tolist() == [0, 0, 0, 1, 1]  # all of i..i+2 safe
    assert through.known.all()


def test_a_failure_end_is_absorbing():
    safe = np.array([1, 1, 1, 1, 1, 1, 0], np.uint8)  # the car left the road after step 6
    w = build_windows([safe], window=2, horizons=[2, 4], label="at", ends=["failure"])
    assert w.end.tolist() == [1, 2, 3, 4, 5, 6]  # the windows right before the failure
    assert w.known.all()
    assert w.labels[:, 0].tolist() == [1, 1, 1, 0, 0, 0]
    assert w.labels[:, 1].tolist() == [1, 0, 0, 0, 0, 0]
    through = build_windows([safe], window=2, horizons=[4], label="through", ends=["failure"])
    assert through.known.all() and through.labels[:, 0].tolist() == [1, 0, 0, 0, 0, 0]


def test_a_time_limit_end_masks_only_the_horizons_it_cuts():
    safe = np.array([1, 1, 1, 1, 0, 1, 1], np.uint8)
    w = build_windows([safe], window=2, horizons=[1, 4], ends=["time_limit"])
    assert w.end.tolist() == [1, 2, 3, 4, 5]  # the last window has no known label
    assert w.known[:, 0].all()
    assert w.known[:, 1].tolist() == [True, True, False, False, False]
    assert (w.labels[~w.known] == 0).all()
    # "through" knows a cut label is unsafe once an unsafe step was seen before the end
    t = build_windows([safe], window=2, horizons=[4], label="through", ends=["time_limit"])
    assert t.end.tolist() == [1, 2, 3, 4]
    assert t.known[:, 0].tolist() == [True, True, True, True]
    assert t.labels[:, 0].tolist() == [0, 0, 0, 0]


def test_windows_never_cross_episodes():
    eps = [np.ones(5, np.uint8), np.zeros(2, np.uint8), np.ones(6, np.uint8)]
    w = build_windows(eps, window=3, horizons=[1], ends=["failure", "failure", "time_limit"])
    assert set(w.episode.tolist()) == {0, 2}  # episode 1 is shorter than a window
    for e, i in zip(w.episode, w.end, strict=True):
        assert i - 2 >= 0 and i < len(eps[e])


def test_bad_window_horizon_or_end_is_a_clear_error():
    with pytest.raises(DataError, match="needs an episode of at least 40 steps"):
        build_windows([np.ones(8, np.uint8)], window=10, horizons=[30])
    with pytest.raises(DataError, match="horizons"):
        build_windows([np.ones(8, np.uint8)], window=2, horizons=[])
    with pytest.raises(DataError, match="unknown episode end"):
        build_windows([np.ones(8, np.uint8)], window=2, horizons=[1], ends=["crashed"])
