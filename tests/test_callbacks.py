"""Masked labels (horizons cut by a censoring end) enter no loss, metric, calibrator or bound."""

from types import SimpleNamespace

import numpy as np
import torch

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


def _trainer(loader=None):
    return SimpleNamespace(logger=None, is_global_zero=True, test_dataloaders=loader)


def _everything(dm, task):
    """Loss on a train batch, test metrics, chosen calibrators and bounds, coverage."""
    task.eval()
    batch = next(iter(dm.loader(dm.datasets["train"], shuffle=False)))
    loss = float(task._loss(batch)[0].detach())
    cal = CalibrationCallback(dm.cal_dataloader(), names=("logistic", "histogram"))
    conf = ConformalCallback(dm.bounds_dataloader(), m=50, n=100, resplits=3)
    test = dm.test_dataloader()
    trainer = _trainer(test)
    cal.on_test_start(trainer, task)
    conf.on_test_start(trainer, task)
    with torch.no_grad():
        for i, b in enumerate(test):
            task.test_step(b, i)
    task.on_test_epoch_end()
    conf.on_test_end(trainer, task)
    return {"loss": loss, **task.test_results, **task.calibration_results,
            "calibrators": [c.name for c in task.calibrators],
            "bounds": [b.bounds.tolist() for b in task.bounds["valid"]]}


def test_masked_labels_change_nothing(tmp_path):
    dm = _datamodule(tmp_path)
    known = dm.datasets["test"].windows.known
    assert (~known[:, 1]).sum() > 100  # the long horizon is cut in many windows
    torch.manual_seed(0)
    task = MonolithicCNNTask(HORIZONS, image_size=16, action_dim=2, hidden=8)
    task.log = lambda *a, **k: None  # no trainer attached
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
