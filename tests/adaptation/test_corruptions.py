import numpy as np
import pytest

from safepred.adaptation.corruptions import (
    FAMILIES,
    GEOMETRIC,
    GEOMETRIC_HELD_OUT,
    GEOMETRIC_TUNING,
    HELD_OUT,
    SEVERITIES,
    TUNING,
    corrupt,
)


@pytest.fixture
def frames():
    rng = np.random.default_rng(0)
    return rng.integers(30, 220, (3, 16, 16, 3), dtype=np.uint8)


def test_every_family_is_tuning_or_held_out_never_both():
    tuning, held_out = set(TUNING) | set(GEOMETRIC_TUNING), set(HELD_OUT) | set(GEOMETRIC_HELD_OUT)
    assert tuning | held_out == set(FAMILIES) == set(SEVERITIES)
    assert not tuning & held_out
    assert set(GEOMETRIC) == set(GEOMETRIC_TUNING) | set(GEOMETRIC_HELD_OUT)


@pytest.mark.parametrize("family", list(FAMILIES))
def test_each_family_keeps_shape_and_dtype_and_grows_with_severity(frames, family):
    x = frames.astype(float)
    gaps = []
    for s in (1, 2, 3):
        out = corrupt(frames, family, s, seed=1)
        assert out.shape == frames.shape and out.dtype == np.uint8
        gaps.append(np.abs(out.astype(float) - x).mean())
    assert 0 < gaps[0] < gaps[1] < gaps[2]


def test_the_direction_of_the_photometric_families(frames):
    m = frames.mean()
    assert corrupt(frames, "dark", 2).mean() < m < corrupt(frames, "bright", 2).mean()
    assert corrupt(frames, "contrast", 2).std() < frames.std()
    cast = corrupt(frames, "color_cast", 2).astype(float).mean((0, 1, 2))
    assert cast[0] > frames[..., 0].mean() and cast[2] < frames[..., 2].mean()


def test_noise_is_the_same_for_a_seed_and_differs_across_seeds(frames):
    a, b = corrupt(frames, "noise", 2, seed=3), corrupt(frames, "noise", 2, seed=3)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, corrupt(frames, "noise", 2, seed=4))


def test_blur_of_a_flat_frame_is_the_frame():
    flat = np.full((1, 8, 8, 3), 77, np.uint8)
    assert np.array_equal(corrupt(flat, "blur", 3), flat)


def test_bad_arguments_are_named(frames):
    with pytest.raises(ValueError, match="unknown camera degradation 'fog'"):
        corrupt(frames, "fog", 1)
    with pytest.raises(ValueError, match="severity must be 1, 2 or 3"):
        corrupt(frames, "dark", 4)
    with pytest.raises(ValueError, match="uint8"):
        corrupt(frames.astype(float), "dark", 1)
