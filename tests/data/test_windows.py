import numpy as np
import pytest

from safepred.data.windows import build_windows
from safepred.errors import DataError


def test_labels_at_and_through_horizon():
    safe = np.array([1, 1, 1, 0, 1, 1, 1, 1], np.uint8)
    at = build_windows([safe], window=2, horizons=[1, 2], label="at")
    assert at.end.tolist() == [1, 2, 3, 4, 5]
    assert at.labels[:, 0].tolist() == [1, 0, 1, 1, 1]  # phi(x_{i+1})
    assert at.labels[:, 1].tolist() == [0, 1, 1, 1, 1]  # phi(x_{i+2})
    through = build_windows([safe], window=2, horizons=[2], label="through")
    assert through.labels[:, 0].tolist() == [0, 0, 0, 1, 1]  # all of i..i+2 safe


def test_windows_never_cross_episodes():
    eps = [np.ones(5, np.uint8), np.zeros(3, np.uint8), np.ones(6, np.uint8)]
    w = build_windows(eps, window=3, horizons=[1])
    assert set(w.episode.tolist()) == {0, 2}  # episode 1 is too short
    for e, i in zip(w.episode, w.end, strict=True):
        assert i - 2 >= 0 and i + 1 < len(eps[e])


def test_too_long_window_or_horizon_is_a_clear_error():
    with pytest.raises(DataError, match="needs episodes of at least 40 steps, the longest has 8"):
        build_windows([np.ones(8, np.uint8)], window=10, horizons=[30])
    with pytest.raises(DataError, match="horizons"):
        build_windows([np.ones(8, np.uint8)], window=2, horizons=[])
