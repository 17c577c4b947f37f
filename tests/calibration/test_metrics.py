import numpy as np
import pytest
import torch

from safepred.calibration.metrics import brier_score, ece, f1_score, false_positive_rate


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
