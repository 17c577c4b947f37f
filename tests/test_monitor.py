import numpy as np
import pytest

from safepred.calibration.calibrators import Calibrator
from safepred.calibration.conformal import concali
from safepred.calibration.postprocess import PostProcessor
from safepred.errors import DataError
from safepred.models import MonolithicCNN
from safepred.monitor import SafetyMonitor


def _monitor():
    rng = np.random.default_rng(0)
    g = rng.uniform(0, 1, 2000)
    bounds = [concali(g, (rng.random(2000) < g).astype(float), q=5, m=50, n=100)] * 2
    return SafetyMonitor(MonolithicCNN(2, image_size=16, action_dim=2), [5, 10], 3, 16, 2,
                         PostProcessor.of([Calibrator("none")] * 2, bounds))


def test_predict_returns_intervals_per_horizon(tmp_path):
    mon = _monitor()
    out = mon.predict(np.zeros((4, 3, 16, 16, 3), np.uint8), np.zeros((4, 3, 2)))
    assert out["p_safe"].shape == (4, 2)
    assert (out["lower"] <= out["p_safe"]).all() and (out["p_safe"] <= out["upper"]).all()
    again = SafetyMonitor.load(mon.save(tmp_path / "m.pt"))
    out2 = again.predict(np.zeros((4, 3, 16, 16, 3), np.uint8), np.zeros((4, 3, 2)))
    assert np.allclose(out["p_safe"], out2["p_safe"])


def test_online_steps_fill_the_window_then_predict():
    mon = _monitor()
    frames = np.random.default_rng(1).integers(0, 255, (3, 16, 16, 3), dtype=np.uint8)
    for t in range(2):  # until the window is full: an alarm, never a default "safe"
        warm = mon.step(frames[t], [0, 0])
        assert warm["status"] == "warming_up" and warm["alarm"].all()
        assert not warm["safe"].any() and np.isnan(warm["p_safe"]).all()
        assert warm["reason"] == f"warming up: {t + 1} of 3 frames"
    r = mon.step(frames[2], [0, 0])
    assert r["status"] == "scored" and r["reason"] == ""
    batch = mon.predict(frames[None], np.zeros((1, 3, 2)))
    assert np.allclose(r["p_safe"], batch["p_safe"][0], atol=1e-6)


def test_bad_input_gets_a_clear_error():
    mon = _monitor()
    with pytest.raises(DataError, match=r"images must have shape \(B, 3, 16, 16, 3\)"):
        mon.predict(np.zeros((1, 3, 32, 32, 3), np.uint8), np.zeros((1, 3, 2)))
    bad = np.zeros((1, 3, 16, 16, 3), np.float32)
    bad[0, 0, 0, 0, 0] = np.nan
    with pytest.raises(DataError, match="NaN"):
        mon.predict(bad, np.zeros((1, 3, 2)))
    with pytest.raises(DataError, match="actions must have shape"):
        mon.predict(np.zeros((1, 3, 16, 16, 3), np.uint8), np.zeros((1, 2, 2)))


def test_non_finite_actions_never_come_out_safe():
    mon = _monitor()
    frames = np.zeros((1, 3, 16, 16, 3), np.uint8)
    for bad in (np.nan, np.inf, -np.inf):
        actions = np.zeros((1, 3, 2))
        actions[0, 1, 0] = bad
        with pytest.raises(DataError, match="actions contain NaN or inf"):
            mon.predict(frames, actions)
        mon.new_episode()
        with pytest.raises(DataError, match="actions contain NaN or inf"):
            mon.step(frames[0, 0], [bad, 0.0])


def test_images_must_be_uint8_or_float_in_unit_range():
    mon = _monitor()
    actions = np.zeros((1, 3, 2))
    with pytest.raises(DataError, match=r"float images must lie in \[0, 1\]"):
        mon.predict(np.full((1, 3, 16, 16, 3), 200.0, np.float32), actions)
    with pytest.raises(DataError, match="uint8"):
        mon.predict(np.zeros((1, 3, 16, 16, 3), np.int64), actions)
    u8 = np.random.default_rng(0).integers(0, 256, (1, 3, 16, 16, 3), dtype=np.uint8)
    same = mon.predict(u8.astype(np.float32) / 255, actions)["p_safe"]
    assert np.allclose(mon.predict(u8, actions)["p_safe"], same, atol=1e-6)


def test_a_calibrator_refuses_non_finite_scores():
    with pytest.raises(ValueError, match="NaN"):
        Calibrator("none")(np.array([0.5, np.nan]))


def test_a_whole_drive_is_scored_like_its_windows_with_each_frame_encoded_once():
    from safepred.models import MonolithicSequence

    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    pred = MonolithicSequence(2, 16, 2, latent_dim=8, hidden=8)
    calls = []
    encode = pred.encoder.encode
    pred.encoder.encode = lambda x: calls.append(len(x)) or encode(x)
    mon = SafetyMonitor(pred, [5, 10], 3, 16, 2)
    rng = np.random.default_rng(2)
    frames = rng.integers(0, 255, (9, 16, 16, 3), dtype=np.uint8)
    actions = rng.normal(size=(9, 2)).astype(np.float32)
    out = mon.predict_episode(frames, actions)
    assert sum(calls) == 9 and out["p_safe"].shape == (7, 2)
    win = np.stack([frames[i:i + 3] for i in range(7)])
    act = np.stack([actions[i:i + 3] for i in range(7)])
    assert np.allclose(out["p_safe"], mon.predict(win, act)["p_safe"], atol=1e-5)
    bad = actions.copy()
    bad[4, 1] = np.nan
    with pytest.raises(DataError, match="NaN"):
        mon.predict_episode(frames, bad)


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def test_loading_a_crafted_file_runs_no_code(tmp_path):
    import torch

    marker = tmp_path / "pwned"
    torch.save({"format": "safepred-monitor/2", "predictor": _Exploit(marker)},
               tmp_path / "evil.pt")
    with pytest.raises(DataError, match="weights only"):
        SafetyMonitor.load(tmp_path / "evil.pt")
    import safepred

    with pytest.raises(DataError):
        safepred.load(str(tmp_path / "evil.pt"))
    assert not marker.exists()


def test_saved_monitor_holds_only_data_and_predicts_the_same(tmp_path):
    from safepred.calibration.calibrators import select_calibrator

    rng = np.random.default_rng(3)
    p = rng.uniform(0, 1, 3000)
    y = (rng.random(3000) < p**2).astype(float)
    cal = select_calibrator(p, y, names=("histogram", "beta")).chosen
    mon = _monitor()
    mon.postprocessor.calibration.calibrators = [cal.as_table(), cal.as_table()]
    frames = rng.integers(0, 255, (5, 3, 16, 16, 3), dtype=np.uint8)
    actions = rng.normal(size=(5, 3, 2))
    out = mon.predict(frames, actions)
    again = SafetyMonitor.load(mon.save(tmp_path / "m.pt"))
    out2 = again.predict(frames, actions)
    for key in ("p_safe", "lower", "upper"):
        assert np.allclose(out[key], out2[key])
    # the lookup table is the calibrator, to within a grid step
    q = rng.uniform(0.01, 0.99, 500)
    assert np.abs(cal.as_table()(q) - cal(q)).max() < 0.02


def _encoder_monitor(label="at", online=False):
    import torch

    from safepred.adaptation.shift import LatentShift
    from safepred.models import MonolithicSequence

    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    g = rng.uniform(0, 1, 2000)
    bounds = [concali(g, (rng.random(2000) < g).astype(float), q=5, m=50, n=100)] * 2
    pred = MonolithicSequence(2, 16, 2, latent_dim=8, hidden=8)
    post = PostProcessor.of([Calibrator("none")] * 2, bounds, alarm=[0.45, 0.55],
                            shift=LatentShift().fit(rng.normal(size=(200, 8))))
    mon = SafetyMonitor(pred, [2, 4], 3, 16, 2, post, info={"label": label})
    if online:
        mon.enable_online()
    return mon


def test_step_over_an_episode_gives_the_numbers_of_predict_over_its_windows(tmp_path):
    mon = _encoder_monitor()
    rng = np.random.default_rng(2)
    frames = rng.integers(0, 255, (12, 16, 16, 3), dtype=np.uint8)
    actions = rng.normal(size=(12, 2)).astype(np.float32)
    steps = [mon.step(f, a) for f, a in zip(frames, actions, strict=True)][2:]
    windows = np.stack([frames[i:i + 3] for i in range(10)])
    win_actions = np.stack([actions[i:i + 3] for i in range(10)])
    batch = mon.predict(windows, win_actions)
    episode = mon.predict_episode(frames, actions)
    for key in ("p_safe", "lower", "upper", "alarm"):
        stepped = np.stack([s[key] for s in steps])
        assert np.allclose(stepped, batch[key], atol=1e-5), key
        assert np.allclose(stepped, episode[key], atol=1e-5), key
    assert np.allclose([s["shift_score"] for s in steps], episode["shift_score"], atol=1e-4)
    assert np.allclose(batch["shift_score"], episode["shift_score"], atol=1e-4)
    assert (batch["alarm"] == (batch["p_safe"] <= np.array([0.45, 0.55]))).all()
    loaded = SafetyMonitor.load(mon.save(tmp_path / "m.pt"))
    assert loaded.postprocessor.alarm.thresholds == [0.45, 0.55]
    assert loaded.shift.threshold == mon.shift.threshold


@pytest.mark.parametrize("label", ["at", "through"])
def test_delayed_outcomes_are_the_training_labels(label):
    """Each prediction is resolved k steps later with exactly the label training gives
    its window (``future_labels``), failures absorbing at the episode's end."""
    from safepred.data.windows import future_labels

    mon = _encoder_monitor(label, online=True)
    seen = []
    mon.online.update = lambda j, g, y: seen.append((j, g, y))
    rng = np.random.default_rng(3)
    safe = (rng.random(15) > 0.3).astype(np.uint8)
    frames = rng.integers(0, 255, (15, 16, 16, 3), dtype=np.uint8)
    preds = []
    for t in range(15):
        r = mon.step(frames[t], [0.0, 0.0], safe=bool(safe[t]))
        if r["status"] == "scored":
            preds.append(r["p_safe"])
    mon.end_episode(failure=True)
    y, known = future_labels(safe, [2, 4], label, np.arange(2, 15), failure=True)
    for j in range(2):
        got = [(g, o) for jj, g, o in seen if jj == j]
        assert len(got) == int(known[:, j].sum()) == 13
        assert np.allclose([g for g, _ in got], [p[j] for p in preds])
        assert [o for _, o in got] == list(y[:, j].astype(float))


def _first_and_last(mon, frames, safe: bool):
    """Step ``mon`` over ``frames`` with the robot's safety ``safe`` at every step; the
    first and the last result."""
    first = last = None
    for f in frames:
        r = mon.step(f, [0.0, 0.0], safe=safe)
        if r["status"] == "scored":
            first, last = first or r, r
    return first, last


def test_online_recalibration_learns_from_delayed_outcomes_and_never_leaks_across_deployments():
    """A robot that is always safe while the model says otherwise: the served chance rises
    towards 1 as outcomes resolve, ``adapted`` says so and ``p_fitted`` keeps the fitted
    chance; a new deployment starts from the fitted calibration again."""
    from safepred.calibration.online import OnlineConfig

    mon = _encoder_monitor()
    mon.enable_online(OnlineConfig(enabled=True, recalibrate=True, lr=0.05))
    rng = np.random.default_rng(5)
    frames = rng.integers(0, 255, (400, 16, 16, 3), dtype=np.uint8)
    first, last = _first_and_last(mon, frames, safe=True)
    assert not first["adapted"].any() and last["adapted"].all()
    assert np.allclose(first["p_safe"], first["p_fitted"])
    assert (last["p_safe"] > last["p_fitted"] + 0.2).all()
    assert mon.recalibration.updates.min() > 300
    mon.reset()
    fresh = [mon.step(f, [0.0, 0.0]) for f in frames[:3]][-1]
    assert not fresh["adapted"].any() and np.allclose(fresh["p_safe"], fresh["p_fitted"])


def test_the_tracked_alarm_learns_from_delayed_outcomes_and_never_leaks_across_deployments():
    """A robot that is always unsafe while the model lets windows pass: the tracked
    thresholds rise as outcomes resolve until unsafe windows pass at about ``alarm_fpr``,
    the output says the threshold in use; a new deployment starts from the fitted ones."""
    from safepred.calibration.online import OnlineConfig

    mon = _encoder_monitor()
    mon.enable_online(OnlineConfig(enabled=True, alarm=True, alarm_gamma=0.2))
    rng = np.random.default_rng(6)
    frames = rng.integers(0, 255, (400, 16, 16, 3), dtype=np.uint8)
    first, last = _first_and_last(mon, frames, safe=False)
    assert np.allclose(first["alarm_threshold"], [0.45, 0.55])
    assert (last["alarm_threshold"] > first["alarm_threshold"]).all()
    assert mon.online_alarm.unsafe.min() > 350
    assert (mon.online_alarm.pass_rate() <= mon.online_alarm.pass_bound()).all()
    mon.reset()
    fresh = [mon.step(f, [0.0, 0.0]) for f in frames[:3]][-1]
    assert np.allclose(fresh["alarm_threshold"], [0.45, 0.55])
    assert not mon.online_alarm.unsafe.any()


def test_inputs_outside_the_training_domain_raise_the_alarm_and_say_why(tmp_path):
    """A finite action far outside training (1e30) or a frame far darker than any seen
    gets an alarm with ``out_of_domain`` set, never a confident "safe" nor an overflow
    error; in-domain windows are untouched; step, predict and predict_episode agree."""
    mon = _encoder_monitor()
    rng = np.random.default_rng(4)
    mon.postprocessor.fit_domain(rng.uniform(-1, 1, (500, 2)), rng.uniform(0.4, 0.6, 500))
    # frames with texture (a uniform frame is featureless for every model)
    frames = rng.integers(100, 157, (10, 16, 16, 3), dtype=np.uint8)
    actions = rng.uniform(-0.5, 0.5, (10, 2)).astype(np.float32)
    actions[6] = 1e30
    frames[2] = 0  # a black frame
    episode = mon.predict_episode(frames, actions)
    # windows of 3 frames end at steps 2..9: the black frame (step 2) lies in those ending
    # at 2, 3, 4, the huge action (step 6) in those ending at 6, 7, 8
    expect = np.array([True, True, True, False, True, True, True, False])
    assert np.isfinite(episode["p_safe"]).all()
    _outside_everywhere(mon, frames, actions, expect, tmp_path)


def _outside_everywhere(mon, frames, actions, expect, tmp_path) -> None:
    """``expect`` (the windows of 3 frames ending at steps 2..9 outside the domain) holds
    in predict_episode (with an alarm and never "safe"), step, predict and after a save
    and load."""
    episode = mon.predict_episode(frames, actions)
    assert (episode["out_of_domain"] == expect).all()
    assert episode["alarm"][expect].all() and (episode["safe"][expect] == 0).all()
    steps = [mon.step(f, a) for f, a in zip(frames, actions, strict=True)][2:]
    assert [bool(s["out_of_domain"]) for s in steps] == expect.tolist()
    windows = np.stack([frames[i:i + 3] for i in range(8)])
    batch = mon.predict(windows, np.stack([actions[i:i + 3] for i in range(8)]))
    assert (batch["out_of_domain"] == expect).all()
    assert np.allclose(batch["p_safe"], episode["p_safe"], atol=1e-5)
    loaded = SafetyMonitor.load(mon.save(tmp_path / "m.pt"))
    assert (loaded.predict_episode(frames, actions)["out_of_domain"] == expect).all()


def test_a_blurred_frame_is_outside_the_domain_in_step_predict_and_the_runtime(tmp_path):
    """Fitted on the sharpness of sharp frames, the monitor flags the windows that hold a
    blurred frame ``out_of_domain`` (an alarm, never "safe"), the same in step, predict and
    predict_episode, after a save and load, and in the exported torch-free runtime; a
    frame blurred sideways only is outside as well."""
    from safepred.adaptation.corruptions import corrupt
    from safepred.adaptation.domain import sharpness

    mon = _encoder_monitor()
    rng = np.random.default_rng(5)
    frames = np.full((10, 16, 16, 3), 230, np.uint8)
    for t in range(10):  # a dark square that moves: sharp edges
        frames[t, 4:10, 2 + t % 6:8 + t % 6] = 20
    gray = frames.mean(-1) / 255
    mon.postprocessor.fit_domain(rng.uniform(-1, 1, (500, 2)), gray.mean((1, 2)),
                                 sharpnesses=sharpness(gray))
    actions = rng.uniform(-0.5, 0.5, (10, 2)).astype(np.float32)
    original = frames[5].copy()
    frames[5] = corrupt(frames[5:6], "blur", 1)[0]
    expect = np.array([False, False, False, True, True, True, False, False])  # ends 2..9
    _outside_everywhere(mon, frames, actions, expect, tmp_path)
    from safepred.export import export
    from safepred.runtime import OnnxMonitor

    runtime = OnnxMonitor.load(export(mon, tmp_path / "bundle"))
    assert (runtime.predict_episode(frames, actions)["out_of_domain"] == expect).all()
    # a sideways motion blur is outside too, though the rows' edges stay sharp
    frames[5] = original
    frames[8] = corrupt(frames[8:9], "motion", 1)[0]
    expect = np.array([False, False, False, False, False, False, True, True])
    assert (runtime.predict_episode(frames, actions)["out_of_domain"] == expect).all()
    assert (mon.predict_episode(frames, actions)["out_of_domain"] == expect).all()


def test_shape_errors_say_what_to_change():
    mon = _monitor()  # windows of 3 frames of 16x16
    frames = np.zeros((2, 3, 16, 16, 3), np.uint8)
    with pytest.raises(DataError, match="last 3 frames"):
        mon.predict(np.zeros((2, 4, 16, 16, 3), np.uint8), np.zeros((2, 4, 2)))
    with pytest.raises(DataError, match="resize frames to 16x16"):
        mon.predict(np.zeros((2, 3, 32, 32, 3), np.uint8), np.zeros((2, 3, 2)))
    with pytest.raises(DataError, match=r"one row per window of images \(2\), got 3"):
        mon.predict(frames, np.zeros((3, 3, 2)))


def test_a_nearly_constant_training_intensity_still_admits_a_slightly_different_camera():
    """CartPole's frames are nearly all white background: their mean intensity spans 0.006.
    The domain widens that by at least ``INTENSITY_FLOOR`` each side, so sensor noise that
    moves the mean by 0.01 is inside, while a frame 0.1 darker is not."""
    from safepred.adaptation.domain import INTENSITY_FLOOR, InputDomain

    rng = np.random.default_rng(0)
    d = InputDomain().fit(rng.uniform(-1, 1, (100, 1)), np.linspace(0.979, 0.985, 100))
    assert np.allclose(d.intensity, [0.979 - INTENSITY_FLOOR, 0.985 + INTENSITY_FLOOR])
    a = np.zeros((3, 1))
    assert d.outside(np.array([0.97, 0.99, 0.88]), a).tolist() == [False, False, True]
    wide = InputDomain().fit(a, np.array([0.2, 0.8, 0.5]))  # a wide range: 10 % of it
    assert np.allclose(wide.intensity, [0.14, 0.86])


def test_an_adapting_monitor_never_rejects_frames_as_bright_as_its_training_frames():
    from safepred.adaptation.domain import InputDomain

    d = InputDomain().fit(np.zeros((10, 1)), np.linspace(0.979, 0.985, 10))  # CartPole
    a = np.zeros((3, 1))
    assert d.outside(np.array([0.98, 0.5, 0.995]), a, adapted=True).tolist() == \
        [False, False, False]
    assert d.outside(np.array([0.01]), a[:1], adapted=True).all()


# ---------------------------------------------------------------- fail closed (issue 47)


def _clean_drive(fitted_model):
    ep = fitted_model.fresh.load(0)
    return np.asarray(ep.images), np.asarray(ep.actions)


def test_an_internal_error_in_step_is_an_alarm_with_its_reason_and_the_window_restarts(
        fitted_model, monkeypatch):
    mon = SafetyMonitor.load(fitted_model.monitor_file)
    frames, actions = _clean_drive(fitted_model)
    for f, a in zip(frames[:mon.window], actions, strict=False):
        mon.step(f, a)

    def broken(latents, actions, memo):
        raise RuntimeError("the head fell over")

    monkeypatch.setattr(mon, "_chances", broken)
    out = mon.step(frames[mon.window], actions[mon.window])
    assert out["status"] == "error" and out["alarm"].all() and not out["safe"].any()
    assert out["reason"] == "error: RuntimeError: the head fell over"
    assert np.isnan(out["p_safe"]).all() and (out["lower"] == 0).all() and (out["upper"] == 1).all()
    monkeypatch.undo()
    # the window starts again: no answer is stitched from frames before and after the error
    again = [mon.step(f, a)["status"] for f, a in zip(frames[:mon.window], actions,
                                                     strict=False)]
    assert again == ["warming_up"] * (mon.window - 1) + ["scored"]


def test_a_corrupt_network_output_is_an_alarm_not_a_safe(fitted_model, monkeypatch):
    mon = SafetyMonitor.load(fitted_model.monitor_file)
    frames, actions = _clean_drive(fitted_model)
    monkeypatch.setattr(mon, "_chances", lambda z, a, memo: np.full((1, len(mon.horizons)),
                                                                    np.nan))
    outs = [mon.step(f, a) for f, a in zip(frames[:mon.window], actions, strict=False)]
    assert outs[-1]["status"] == "error" and "weights are corrupt" in outs[-1]["reason"]
    assert all(o["alarm"].all() for o in outs)


@pytest.mark.parametrize("kind", ["grey", "mean colour", "noise", "black"])
def test_a_frame_the_model_cannot_judge_is_outside_on_every_path(fitted_model, kind):
    """A covered, failed or noisy camera: no edges, no contrast, or all noise."""
    mon = SafetyMonitor.load(fitted_model.monitor_file)
    frames, actions = _clean_drive(fitted_model)
    s = mon.image_size
    rng = np.random.default_rng(0)
    bad = {"grey": np.full((s, s, 3), 128, np.uint8),
           "mean colour": np.broadcast_to(frames.mean((0, 1, 2)).astype(np.uint8),
                                          (s, s, 3)).copy(),
           "noise": rng.integers(0, 256, (s, s, 3), dtype=np.uint8),
           "black": np.zeros((s, s, 3), np.uint8)}[kind]
    window = np.stack([bad] * mon.window)[None]
    out = mon.predict(window, actions[None, :mon.window])
    assert out["out_of_domain"].all() and out["alarm"].all() and not out["safe"].any()
    assert out["reason"][0]
    for f, a in zip(frames[:mon.window - 1], actions, strict=False):
        mon.step(f, a)
    step = mon.step(bad, actions[mon.window - 1])
    assert step["out_of_domain"] and step["alarm"].all() and step["reason"] == out["reason"][0]
    # the clean frames of a fresh drive stay inside
    clean = mon.predict_episode(frames, actions)
    assert not clean["out_of_domain"].any() and not any(clean["reason"])


def test_a_frozen_camera_is_outside_once_it_repeats_longer_than_any_training_drive(
        fitted_model):
    mon = SafetyMonitor.load(fitted_model.monitor_file)
    frames, actions = _clean_drive(fitted_model)
    limit = mon.postprocessor.domain.still_max
    assert limit >= 10
    outs = [mon.step(frames[5], actions[5]) for _ in range(limit + 2)]
    assert not any(o["out_of_domain"] for o in outs[:limit])
    assert outs[-1]["out_of_domain"] and outs[-1]["alarm"].all()
    assert outs[-1]["reason"] == f"camera frozen (more than {limit} identical frames)"
    stuck = np.repeat(frames[5:6], limit + 2, 0)
    episode = mon.predict_episode(stuck, np.repeat(actions[5:6], limit + 2, 0))
    assert episode["out_of_domain"][-1] and not episode["out_of_domain"][0]


def test_adaptation_learns_only_from_frames_inside_the_domain(fitted_model):
    """300 black frames, then a new episode: the clean frames get the answers of a monitor
    that never saw the black ones (the tiny fit's P(safe) fell from 0.875 to 0 before)."""
    mon = SafetyMonitor.load(fitted_model.monitor_file)
    assert mon.norm is not None and mon.adapt == "always"
    frames, actions = _clean_drive(fitted_model)
    black = np.zeros_like(frames[0])
    for _ in range(300):
        out = mon.step(black, actions[0])
    assert out["out_of_domain"] and mon._adapted_frames() == 0
    mon.new_episode()
    fresh = SafetyMonitor.load(fitted_model.monitor_file)
    for f, a in zip(frames, actions, strict=True):
        x, y = mon.step(f, a), fresh.step(f, a)
        assert x["status"] == y["status"]
        if x["status"] == "scored":
            assert np.array_equal(x["p_safe"], y["p_safe"])
            assert np.array_equal(x["alarm"], y["alarm"])


def test_reset_restores_the_fitted_statistics_and_new_episode_keeps_the_deployments(
        fitted_model):
    mon = SafetyMonitor.load(fitted_model.monitor_file)
    frames, actions = _clean_drive(fitted_model)
    windows = np.stack([frames[i:i + mon.window] for i in range(5)])
    acts = np.stack([actions[i:i + mon.window] for i in range(5)])
    fitted = mon.predict(windows, acts)["p_safe"]
    for f, a in zip(frames, actions, strict=True):
        mon.step(f, a)
    moved = mon._adapted_frames()
    assert moved > 0
    mon.new_episode()  # the same deployment: what it adapted to stays
    assert mon._adapted_frames() == moved
    assert not np.array_equal(mon.predict(windows, acts)["p_safe"], fitted)
    mon.reset()  # the fitted model again, to the last digit
    assert mon._adapted_frames() == 0
    assert np.array_equal(mon.predict(windows, acts)["p_safe"], fitted)


def test_a_flipped_bit_or_an_edited_setting_never_loads(fitted_model, tmp_path):
    """40 random bit flips in the monitor file: each is refused in one line, or (where the
    flip hit bytes that hold no content) loads to the same answers."""
    import torch

    data = fitted_model.monitor_file.read_bytes()
    frames, actions = _clean_drive(fitted_model)
    window, acts = frames[None, :2], actions[None, :2]
    want = SafetyMonitor.load(fitted_model.monitor_file).predict(window, acts)["p_safe"]
    rng = np.random.default_rng(0)
    refused = 0
    for n in range(40):
        flipped = bytearray(data)
        at = int(rng.integers(len(data)))
        flipped[at] ^= 1 << int(rng.integers(8))
        path = tmp_path / f"flip{n}.pt"
        path.write_bytes(bytes(flipped))
        try:
            got = SafetyMonitor.load(path).predict(window, acts)["p_safe"]
        except DataError as exc:
            assert "\n" not in str(exc) and str(path) in str(exc)
            refused += 1
        else:
            assert np.array_equal(got, want), f"flip at byte {at} changed the answer"
    assert refused > 30
    # an edited setting (the domain dropped) with the file otherwise whole
    state = torch.load(fitted_model.monitor_file, weights_only=True)
    state["postprocessor"]["domain"] = None
    torch.save(state, tmp_path / "edited.pt")
    with pytest.raises(DataError, match="damaged or was edited"):
        SafetyMonitor.load(tmp_path / "edited.pt")
    del state["digest"]  # saved before digests: refused unless asked for
    torch.save(state, tmp_path / "old.pt")
    with pytest.raises(DataError, match="carries no digest"):
        SafetyMonitor.load(tmp_path / "old.pt")
    assert SafetyMonitor.load(tmp_path / "old.pt", verify=False).postprocessor.domain is None


def test_no_answer_spans_a_refused_frame(tmp_path):
    """A frame or action refused mid-drive: the window starts again, so the next answers
    warm up instead of stitching frames from before and after the gap."""
    mon = _monitor()
    frames = np.random.default_rng(1).integers(0, 255, (4, 16, 16, 3), dtype=np.uint8)
    for f in frames[:2]:
        mon.step(f, [0.0, 0.0])
    bad = frames[2].astype(np.float32)
    bad[0, 0, 0] = np.nan
    with pytest.raises(DataError, match="NaN"):
        mon.step(bad, [0.0, 0.0])
    assert mon.step(frames[3], [0.0, 0.0])["status"] == "warming_up"


def test_a_monitor_without_a_fitted_domain_still_refuses_a_uniform_or_frozen_camera():
    """Every model, whatever it was fitted with: a uniform frame is featureless and a
    camera frozen for STILL_CAP frames is outside; the interval of a window outside the
    domain is [0, 1] (the bounds vouch for nothing there)."""
    from safepred.adaptation.domain import STILL_CAP

    mon = _monitor()
    out = mon.predict(np.zeros((1, 3, 16, 16, 3), np.uint8), np.zeros((1, 3, 2)))
    assert out["out_of_domain"].all() and out["alarm"].all()
    assert out["reason"][0].startswith("featureless")
    assert (out["lower"] == 0).all() and (out["upper"] == 1).all()
    frame = np.random.default_rng(0).integers(0, 255, (16, 16, 3), dtype=np.uint8)
    outs = [mon.step(frame, [0.0, 0.0]) for _ in range(STILL_CAP + 1)]
    assert not any(o["out_of_domain"] for o in outs[:STILL_CAP])
    assert outs[-1]["reason"] == f"camera frozen (more than {STILL_CAP} identical frames)"


def test_a_repeated_frame_moves_the_adapted_statistics_once(fitted_model, monkeypatch):
    mon = SafetyMonitor.load(fitted_model.monitor_file)
    frames, actions = _clean_drive(fitted_model)
    seen = []
    monkeypatch.setattr(mon, "_observe", lambda x: seen.append(x))
    for _ in range(12):
        mon.step(frames[3], actions[3])
    mon.step(frames[4], actions[4])
    assert len(seen) == 2
