"""Masked labels (horizons cut by a censoring end) enter no loss, metric, calibrator or bound."""

import numpy as np
import pytest
import torch

from safepred.calibration.postprocess import (
    Calibration,
    CalibrationConfig,
    Conformal,
    ConformalConfig,
)
from safepred.callbacks import CalibrationCallback, ConformalCallback, predict_loader
from safepred.data.datamodule import SequenceDataModule
from safepred.data.store import Episode, EpisodeStore
from safepred.tasks import MonolithicCNNTask

HORIZONS = [2, 6]


def _datamodule(tmp_path):
    store = EpisodeStore.create(tmp_path, {"image_shape": [16, 16, 3], "action_dim": 2})
    rng = np.random.default_rng(0)
    for e in range(40):
        n = int(rng.integers(10, 25))
        safe = (rng.random(n) > 0.3).astype(np.uint8)
        imgs = rng.integers(0, 256, (n, 16, 16, 3), dtype=np.uint8)
        store.write_episode(e, Episode(imgs, rng.normal(size=(n, 2)).astype(np.float32),
                                       np.zeros((n, 1), np.float32), safe,
                                       {"end": "time_limit"}))
    dm = SequenceDataModule(str(tmp_path), window=2, horizons=HORIZONS, batch_size=16)
    dm.setup()
    return dm


def _flip_masked(dm):
    """The same data with every unknown label set to 1 (they were 0)."""
    w = dm.datasets["train"].windows
    w.labels[~w.known] = 1  # all splits share one Windows index


def _test(dm, task, order=("calibration", "conformal"), names=("logistic", "histogram")):
    """A real Lightning test run with both callbacks: every logged metric, the fitted
    calibrators and bounds."""
    import lightning as L

    task.calibration = Calibration(CalibrationConfig(names=list(names)))
    task.conformal = Conformal(ConformalConfig(m=50, n=100, resplits=3))
    made = {"calibration": CalibrationCallback(task.calibration, dm.cal_dataloader()),
            "conformal": ConformalCallback(task.conformal, dm.bounds_dataloader(),
                                           task.calibration)}
    trainer = L.Trainer(logger=False, callbacks=[made[o] for o in order], accelerator="cpu",
                        enable_progress_bar=False, enable_model_summary=False)
    trainer.test(task, dataloaders=dm.test_dataloader(), verbose=False)
    return {**{k: float(v) for k, v in trainer.callback_metrics.items()},
            "calibrators": [c.name for c in task.calibration.calibrators],
            "bounds": [b.bounds.tolist() for b in task.conformal.bounds["valid"]]}


def _everything(dm, task):
    """Loss on a train batch, test metrics, chosen calibrators and bounds, coverage."""
    task.eval()
    batch = next(iter(dm.loader(dm.datasets["train"], shuffle=False)))
    loss = float(task.current.loss(task.predictor, batch)[0].detach())
    return {"loss": loss, **_test(dm, task)}


def test_masked_labels_change_nothing(tmp_path):
    dm = _datamodule(tmp_path)
    known = dm.datasets["test"].windows.known
    assert (~known[:, 1]).sum() > 100  # the long horizon is cut in many windows
    torch.manual_seed(0)
    task = MonolithicCNNTask(HORIZONS, image_size=16, action_dim=2, hidden=8)
    before = _everything(dm, task)
    _flip_masked(dm)
    after = _everything(dm, task)
    assert before.keys() == after.keys()
    for key, value in before.items():
        if isinstance(value, str) or (isinstance(value, list) and isinstance(value[0], str)):
            assert after[key] == value, key
        else:
            assert np.allclose(after[key], value, equal_nan=True), key
    p, y, k = predict_loader(task, dm.test_dataloader())
    assert (y[~k] == 1).all() and p.shape == k.shape


def test_the_callbacks_give_the_same_result_in_either_order(tmp_path):
    """The bounds need the calibration: they are fitted when the test epoch starts, after
    every callback's test start, so the two callbacks may be listed in either order."""
    dm = _datamodule(tmp_path)
    torch.manual_seed(0)
    task = MonolithicCNNTask(HORIZONS, image_size=16, action_dim=2, hidden=8)
    a = _test(dm, task, ("calibration", "conformal"))
    b = _test(dm, task, ("conformal", "calibration"))
    assert a.keys() == b.keys() and "conformal/valid/coverage_k2" in a
    assert "test/ece_calibrated_k6" in a and "test/f1_k2" in a
    for key, value in a.items():
        assert np.allclose(b[key], value, equal_nan=True) if not isinstance(value, list) \
            else b[key] == value, key


def test_bounds_without_a_fitted_calibration_are_a_clear_error(tmp_path):
    import lightning as L

    from safepred.errors import ConfigError

    dm = _datamodule(tmp_path)
    task = MonolithicCNNTask(HORIZONS, image_size=16, action_dim=2, hidden=8)
    task.calibration, task.conformal = Calibration(), Conformal(ConformalConfig(m=50, n=100))
    only = ConformalCallback(task.conformal, dm.bounds_dataloader(), task.calibration)
    trainer = L.Trainer(logger=False, callbacks=[only], accelerator="cpu",
                        enable_progress_bar=False, enable_model_summary=False)
    with pytest.raises(ConfigError, match="CalibrationCallback"):
        trainer.test(task, dataloaders=dm.test_dataloader(), verbose=False)


def test_the_fitted_post_processors_are_inside_the_saved_model(tmp_path):
    """The monitor file holds the calibration and bounds the callbacks fitted: loaded, it
    gives the calibrated scores and intervals of the fitted post-processors."""
    from safepred.monitor import SafetyMonitor

    dm = _datamodule(tmp_path / "data")
    torch.manual_seed(0)
    task = MonolithicCNNTask(HORIZONS, image_size=16, action_dim=2, hidden=8)
    _test(dm, task)
    monitor = SafetyMonitor(task.predictor, HORIZONS, 2, 16, 2, task.calibration.calibrators,
                            task.conformal.deployed, task.threshold, {})
    loaded = SafetyMonitor.load(monitor.save(tmp_path / "monitor.pt"))
    batch = next(iter(dm.test_dataloader()))
    images = (batch["images"].permute(0, 1, 3, 4, 2).numpy() * 255).round().astype(np.uint8)
    out = loaded.predict(images, batch["actions"].numpy())
    raw = torch.sigmoid(task.predictor(torch.as_tensor(images).permute(0, 1, 4, 2, 3) / 255.0,
                                       batch["actions"])).detach().numpy()
    assert np.allclose(out["p_safe"], task.calibration(raw), atol=1e-5)
    for j, b in enumerate(task.conformal.deployed):
        lo, _ = b.interval(out["p_safe"][:, j])
        assert np.allclose(out["lower"][:, j], lo, atol=1e-6)
