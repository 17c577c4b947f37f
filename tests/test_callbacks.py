"""Masked labels (horizons cut by a censoring end) enter no loss, metric, calibrator or bound."""

import numpy as np
import pytest
import torch

from safepred.calibration.postprocess import (
    CalibrationConfig,
    ConformalConfig,
    MonitorConfig,
    PostProcessor,
    Scored,
)
from safepred.callbacks import PostProcessCallback, predict_loader
from safepred.data.datamodule import SequenceDataModule
from safepred.data.store import Episode, EpisodeStore
from safepred.errors import ConfigError
from safepred.models import MonolithicCNN
from safepred.tasks import task_for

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


def _test(dm, task, names=("logistic", "histogram")):
    """A real Lightning test run with the post-processing callback: every logged metric,
    the fitted calibrators and bounds."""
    import lightning as L

    task.postprocessor = PostProcessor(CalibrationConfig(names=list(names)),
                                       ConformalConfig(m=50, n=100, resplits=3))
    trainer = L.Trainer(logger=False, accelerator="cpu", enable_progress_bar=False,
                        enable_model_summary=False,
                        callbacks=[PostProcessCallback(dm.cal_dataloader(),
                                                       dm.bounds_dataloader())])
    trainer.test(task, dataloaders=dm.test_dataloader(), verbose=False)
    post = task.postprocessor
    return {**{k: float(v) for k, v in trainer.callback_metrics.items()},
            "calibrators": [c.name for c in post.calibration.calibrators],
            "bounds": [b.bounds.tolist() for b in post.conformal.bounds["valid"]]}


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
    task = task_for(MonolithicCNN(len(HORIZONS), 16, 2, hidden=8), HORIZONS)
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


def _scored(rng, n=3000, groups=60, power=1.0):
    p = rng.uniform(0, 1, (n, 2))
    y = (rng.random((n, 2)) < p**power).astype(float)
    return Scored(p, y, np.ones_like(y, bool), rng.integers(0, groups, n))


def test_the_postprocessor_fits_in_its_declared_order_and_val_fits_only_the_bounds():
    """Calibrators, bin counts and alarms come from cal; the bounds from val, of calibrated
    scores: changing val changes the bounds and nothing else."""
    rng = np.random.default_rng(0)
    cal, val = _scored(rng, power=2.0), _scored(rng, power=2.0)
    settings = (CalibrationConfig(names=["isotonic"]), ConformalConfig(m=50, n=200),
                MonitorConfig(max_fpr=0.1))
    a = PostProcessor(*settings).fit(cal, val)
    other = Scored(val.probs, 1 - val.labels, val.known, val.groups)
    b = PostProcessor(*settings).fit(cal, other)
    assert [s for s, _ in PostProcessor.STEPS][:4] == ["calibration", "bins", "bounds", "alarm"]
    q = np.linspace(0, 1, 101)[:, None].repeat(2, 1)
    assert np.allclose(a.calibration(q), b.calibration(q))
    assert a.alarm.thresholds == b.alarm.thresholds and a.conformal.chosen_q == b.conformal.chosen_q
    assert not np.allclose(a.bounds[0].bounds, b.bounds[0].bounds)
    # the bounds are of the calibrated val scores: refitting them by hand gives the same
    from safepred.calibration.conformal import concali

    g = a.calibration(val.probs)
    c = settings[1]
    again = concali(g[:, 0], val.labels[:, 0], c.alpha, a.conformal.chosen_q[0], c.m, c.n,
                    "valid", c.seed, val.groups)
    assert np.allclose(again.bounds, a.bounds[0].bounds)


def test_one_call_answers_and_a_saved_postprocessor_answers_the_same():
    from safepred.monitor import _arrays, _tensors

    rng = np.random.default_rng(1)
    post = PostProcessor(CalibrationConfig(names=["logistic"]), ConformalConfig(m=50, n=100),
                         MonitorConfig(max_fpr=0.2, on="lower")).fit(
        _scored(rng), _scored(rng), cal_latents=rng.normal(size=(300, 4)))
    raw = rng.uniform(0, 1, (50, 2))
    out = post(raw, latents=rng.normal(size=(50, 4)))
    assert set(out) == {"p_safe", "lower", "upper", "safe", "alarm", "raw", "shift_score",
                        "shifted"}
    assert (out["lower"] <= out["p_safe"]).all() and (out["p_safe"] <= out["upper"]).all()
    assert (out["alarm"] == (out["lower"] <= np.array(post.alarm.thresholds))).all()
    again = PostProcessor.from_state(_arrays(_tensors(post.state())))
    out2 = again(raw, latents=rng.normal(size=(50, 4)))
    for key in ("p_safe", "lower", "upper", "safe", "alarm"):
        assert np.array_equal(out[key], out2[key]), key
    # unfitted: the raw scores, no interval, an alarm at P(safe) <= 0.5
    bare = PostProcessor()(raw)
    assert np.array_equal(bare["p_safe"], raw) and np.array_equal(bare["lower"], raw)
    assert (bare["alarm"] == (raw <= 0.5)).all()


def test_a_shifted_window_gets_the_configured_answer_and_the_policy_is_saved():
    """keep: the usual alarm; alarm: always one when the shift score flags the window;
    lower: the interval's lower end is compared. Unflagged windows never change."""
    from safepred.monitor import _arrays, _tensors

    rng = np.random.default_rng(2)
    cal, val = _scored(rng), _scored(rng)
    latents = rng.normal(size=(300, 4))
    raw = rng.uniform(0, 1, (200, 2))
    near, far = rng.normal(size=(100, 4)), rng.normal(size=(100, 4)) + 50.0
    z = np.concatenate([near, far])
    outs = {}
    for policy in ("keep", "alarm", "lower"):
        post = PostProcessor(CalibrationConfig(names=["logistic"]), ConformalConfig(m=50, n=100),
                             MonitorConfig(max_fpr=0.2, when_shifted=policy)).fit(
            cal, val, cal_latents=latents)
        outs[policy] = post(raw, latents=z)
        again = PostProcessor.from_state(_arrays(_tensors(post.state())))
        assert again.alarm.config.when_shifted == policy
        assert np.array_equal(again(raw, latents=z)["alarm"], outs[policy]["alarm"])
    shifted = outs["keep"]["shifted"]
    assert shifted[100:].all() and shifted[:100].mean() < 0.1
    keep, alarm, lower = (outs[p]["alarm"] for p in ("keep", "alarm", "lower"))
    still = ~shifted
    assert np.array_equal(keep[still], alarm[still]) and np.array_equal(keep[still], lower[still])
    assert alarm[shifted].all() and not keep[shifted].all()
    t = np.array(post.alarm.thresholds)
    expect = keep[shifted] | (outs["lower"]["lower"][shifted] <= t)
    assert np.array_equal(lower[shifted], expect) and (lower[shifted] >= keep[shifted]).all()
    with pytest.raises(ConfigError, match="monitor.when_shifted must be one of"):
        MonitorConfig(when_shifted="ignore")


def test_the_fitted_post_processors_are_inside_the_saved_model(tmp_path):
    """The monitor file holds the post-processor the callback fitted: loaded, it gives the
    calibrated scores, intervals and alarms that the task's test step gave."""
    from safepred.monitor import SafetyMonitor

    dm = _datamodule(tmp_path / "data")
    torch.manual_seed(0)
    task = task_for(MonolithicCNN(len(HORIZONS), 16, 2, hidden=8), HORIZONS)
    _test(dm, task)
    monitor = SafetyMonitor(task.predictor, HORIZONS, 2, 16, 2, task.postprocessor, {})
    loaded = SafetyMonitor.load(monitor.save(tmp_path / "monitor.pt"))
    batch = next(iter(dm.test_dataloader()))
    images = (batch["images"].permute(0, 1, 3, 4, 2).numpy() * 255).round().astype(np.uint8)
    out = loaded.predict(images, batch["actions"].numpy())
    task.eval()
    with torch.inference_mode():  # as Lightning's test loop runs it
        step = task.test_step({"images": torch.as_tensor(images).permute(0, 1, 4, 2, 3) / 255.0,
                               "actions": batch["actions"], "labels": batch["labels"]}, 0)
    assert np.allclose(out["p_safe"], step["calibrated"].numpy(), atol=1e-5)
    assert np.allclose(out["lower"], step["lower"].numpy(), atol=1e-5)
    assert (out["alarm"] == step["alarm"].numpy()).mean() > 0.99
