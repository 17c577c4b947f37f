import numpy as np
import pytest
import torch

from safepred.calibration.metrics import (
    brier_score,
    ece,
    ece_change,
    f1_score,
    false_positive_rate,
)


def test_fpr_counts_unsafe_predicted_safe():
    y = np.array([1, 1, 0, 0, 0])
    pred = np.array([1, 0, 1, 0, 0])
    assert false_positive_rate(y, pred) == pytest.approx(1 / 3)
    assert f1_score(y, pred) == pytest.approx(2 * 1 / (2 * 1 + 1 + 1))


def test_ece_agrees_with_netcal_and_torchmetrics():
    from netcal.metrics import ECE
    from torchmetrics.classification import BinaryCalibrationError

    rng = np.random.default_rng(0)
    p = rng.uniform(0, 1, 5000)
    y = (rng.random(5000) < p**2).astype(int)
    ours = ece(p, y, bins=10)
    tm = BinaryCalibrationError(n_bins=10, norm="l1")(torch.tensor(p), torch.tensor(y)).item()
    assert ours == pytest.approx(tm, abs=1e-9)
    assert ours == pytest.approx(ECE(bins=10).measure(p, y), abs=1e-9)
    assert ours == pytest.approx(ECE(bins=10).measure(np.stack([1 - p, p], 1), y), abs=1e-9)
    assert ece(p, y, bins=10, adaptive=True) > 0
    assert brier_score(p, y) == pytest.approx(np.mean((p - y) ** 2))


def test_the_per_horizon_torchmetrics_equal_the_numpy_metrics_on_known_labels():
    """The MetricCollection the task logs (per horizon, masked labels left out, updated in
    batches) gives exactly the numpy F1 / FPR / ECE / Brier of the known labels."""
    from safepred.calibration.metrics import safety_metrics

    rng = np.random.default_rng(1)
    p = rng.uniform(0, 1, (3000, 3))
    y = (rng.random((3000, 3)) < p**2).astype(float)
    known = rng.random((3000, 3)) > 0.2
    metrics = safety_metrics(3, threshold=0.5)
    for i in range(0, 3000, 256):
        metrics.update(torch.tensor(p[i:i + 256], dtype=torch.float32),
                       torch.tensor(y[i:i + 256]), torch.tensor(known[i:i + 256]))
    out = metrics.compute()
    p32 = p.astype(np.float32).astype(float)  # the task's probabilities are float32
    for j in range(3):
        k = known[:, j]
        assert float(out["f1"][j]) == pytest.approx(f1_score(y[k, j], p32[k, j] > 0.5))
        assert float(out["fpr"][j]) == pytest.approx(false_positive_rate(y[k, j],
                                                                         p32[k, j] > 0.5))
        assert float(out["ece"][j]) == pytest.approx(ece(p32[k, j], y[k, j]), abs=1e-9)
        assert float(out["brier"][j]) == pytest.approx(brier_score(p32[k, j], y[k, j]),
                                                       abs=1e-9)


def _correlated_episodes(rng, episodes: int = 60, length: int = 40):
    """Scores and outcomes of episodes whose windows share one chance (strongly correlated
    outcomes, as in a drive): the score is the episode's chance, so it is calibrated."""
    chance = rng.uniform(0.5, 1.0, episodes)
    groups = np.repeat(np.arange(episodes), length)
    outcome = rng.random(episodes) < chance  # one outcome per episode: fully correlated
    return chance[groups], outcome[groups].astype(float), groups


def test_the_ece_standard_errors_are_the_spread_of_the_ece_over_fresh_test_sets():
    rng = np.random.default_rng(0)
    eces, ses, window_ses = [], [], []
    for r in range(60):
        p, y, groups = _correlated_episodes(rng)
        raw = p ** 3  # miscalibrated raw scores; the chance itself is the calibrated one
        out = ece_change(raw, p, y, groups, repeats=100, seed=r)
        eces.append(out["ece_calibrated"])
        ses.append(out["ece_calibrated_se"])
        window_ses.append(ece_change(raw, p, y, None, repeats=100, seed=r)["ece_calibrated_se"])
        assert out["ece_change"] == pytest.approx(out["ece_calibrated"] - out["ece_raw"])
    spread = np.std(eces)
    # resampling whole episodes gives the spread of fresh test sets (within 35 %); treating
    # windows as independent draws understates it several times over
    assert 0.65 * spread < np.mean(ses) < 1.35 * spread
    assert np.mean(window_ses) < 0.4 * spread


def test_a_real_improvement_lies_beyond_noise_and_no_change_has_none():
    rng = np.random.default_rng(1)
    p, y, groups = _correlated_episodes(rng, episodes=200)
    better = ece_change(p ** 3, p, y, groups)
    assert better["ece_change"] < -2 * better["ece_change_se"]
    same = ece_change(p, p, y, groups)
    assert same["ece_change"] == 0 and same["ece_change_se"] == 0
