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
