"""The camera mount: a moved view is measured, noticed and undone from unlabelled frames."""

import numpy as np
import pytest

from safepred.adaptation.corruptions import corrupt
from safepred.adaptation.mount import (
    Mount,
    MountTracker,
    affine,
    align,
    horizon,
    joined,
    undo,
    warp,
)

S = 32


def road(rng, n: int, size: int = S, offset: float = 0.0) -> np.ndarray:
    """``n`` frames (n, size, size, 3) uint8 of a synthetic road: a bright sky over a dark
    ground, a horizon a third of the way down and two lane lines converging on it, the
    car wobbling a little in its lane from frame to frame (and kept ``offset`` pixels,
    at the frame's bottom, off the lane's centre), with sensor noise."""
    yy, xx = np.mgrid[0:size, 0:size].astype(float)
    horizon = size / 3
    out = np.empty((n, size, size, 3), np.uint8)
    for i in range(n):
        wobble = offset + rng.normal(0, 0.6)
        img = np.where(yy < horizon, 200.0, 60.0)
        depth = np.clip((yy - horizon) / (size - horizon), 0, 1)
        for side in (-1, 1):
            x_line = size / 2 + wobble * depth + side * (2 + 0.4 * size * depth)
            img += np.where((yy > horizon) & (np.abs(xx - x_line) < 1.0 + depth), 120.0, 0.0)
        img = img + rng.normal(0, 6, img.shape)
        out[i] = np.clip(img, 0, 255)[..., None].repeat(3, -1).astype(np.uint8)
    return out


def gray(frames: np.ndarray) -> np.ndarray:
    return frames.mean(-1) / 255.0


def _fitted(ground: bool) -> Mount:
    rng = np.random.default_rng(0)
    reference = gray(road(rng, 400)).mean(0)
    clean = [gray(road(rng, int(rng.integers(30, 60)))) for _ in range(20)]
    return Mount(min_frames=20, every=5, memory=160, ground=ground).fit(reference, clean,
                                                                         deployments=20)


@pytest.fixture(scope="module")
def mount():
    return _fitted(ground=False)


@pytest.fixture(scope="module")
def ground_mount():
    """The same check for a camera over the ground (the ground's slide fitted)."""
    return _fitted(ground=True)


@pytest.mark.parametrize("move", [(3.0, 0.0, 0.0), (0.0, 0.0, 5.0), (-2.5, 1.5, -4.0),
                                  (1.6, -2.0, 6.0)])
def test_align_recovers_a_known_shift_and_roll_to_within_a_pixel_and_a_degree(move):
    rng = np.random.default_rng(1)
    reference = gray(road(rng, 200)).mean(0)
    moved = warp(reference, affine(*move, size=reference.shape))
    found, match = align(reference, moved)
    assert np.abs(found[:2] - move[:2]).max() < 1.0 and abs(found[2] - move[2]) < 1.0
    assert match > 0.9
    # undoing the move found is as good as undoing the true one, away from the border
    inner = (slice(8, -8), slice(8, -8))
    back = warp(moved, undo(found, reference.shape))[inner]
    best = warp(moved, undo(np.array(move), reference.shape))[inner]
    assert np.abs(back - best).mean() < 0.3 * np.abs(moved[inner] - best).mean()


def test_the_geometric_corruptions_are_moves_the_mount_measures():
    rng = np.random.default_rng(2)
    frames = road(rng, 200)
    reference = gray(frames).mean(0)
    cases = {"shift": (0.08 * S, 0, 0), "roll": (0, 0, 8.0), "pitch": (0, 0.08 * S, 0)}
    for family, move in cases.items():
        found, _ = align(reference, gray(corrupt(frames, family, 2)).mean(0))
        assert np.allclose(found, move, atol=1.0), (family, found)


def test_a_squeezed_camera_rolls_in_its_own_pixels():
    """A 4:3 camera read as a square frame: its roll is D R D^-1 (D = diag(1, 4/3)) in the
    frame; the alignment told the squeeze finds the camera's roll and undoes it, where a
    square rotation is no match; a roll of the squeezed camera is the ``roll`` family
    given the same aspect; a mount saved before the aspect is square."""
    a = 4 / 3
    m = affine(angle=8.0, size=(S, S), aspect=a)[:, :2]
    t = np.radians(8.0)
    d = np.diag([1.0, a])
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    assert np.allclose(m, d @ rot @ np.linalg.inv(d))
    assert np.array_equal(affine(1.0, 2.0, 5.0, size=(S, S)),
                          affine(1.0, 2.0, 5.0, size=(S, S), aspect=1.0))
    rng = np.random.default_rng(3)
    frames = road(rng, 200)
    reference = gray(frames).mean(0)
    rolled = gray(corrupt(frames, "roll", 2, aspect=a)).mean(0)
    found, match = align(reference, rolled, aspect=a)
    square, square_match = align(reference, rolled)
    assert abs(found[2] - 8.0) < 1.0 and np.abs(found[:2]).max() < 1.0
    assert match > square_match
    inner = (slice(8, -8), slice(8, -8))
    back = warp(rolled, undo(found, reference.shape, a))[inner]
    assert np.abs(back - reference[inner]).mean() < 0.5 * np.abs(rolled - reference)[inner].mean()
    older = Mount(min_frames=20, aspect=a)
    older.reference = reference
    state = older.state()
    assert Mount.from_state(state).aspect == a
    del state["aspect"]
    assert Mount.from_state(state).aspect == 1.0
    with pytest.raises(ValueError, match="aspect must be > 0"):
        Mount(aspect=0.0)


def test_a_car_that_keeps_off_its_lanes_centre_is_no_camera_moved_sideways():
    """Over the ground a car's sideways offset slides the near road more than the far (a
    shear about the horizon), a camera turned sideways shifts every row alike: with the
    ground's slide fitted (``pivot``) the first is no move and the second still one."""
    rng = np.random.default_rng(4)
    frames = road(rng, 300)
    reference = gray(frames).mean(0)
    pivot = horizon(reference)
    assert abs(pivot - S / 3) <= 1
    kept_off = gray(road(rng, 300, offset=4.0)).mean(0)
    plain, _ = align(reference, kept_off)
    slid, match = align(reference, kept_off, pivot=pivot)
    assert abs(plain[0]) > 1.0  # without the slide the offset reads as the camera's
    assert np.abs(slid).max() < 0.5 and match > 0.9
    for car in (frames, road(rng, 300, offset=4.0)):  # a turned camera, the car anywhere
        found, _ = align(reference, gray(corrupt(car, "shift", 2)).mean(0), pivot=pivot)
        assert abs(found[0] - 0.08 * S) < 1.0 and abs(found[2]) < 1.0, found
    rolled, _ = align(reference, gray(corrupt(frames, "roll", 2)).mean(0), pivot=pivot)
    assert abs(rolled[2] - 8.0) < 1.0, rolled


def test_a_mount_fitted_over_the_ground_keeps_its_horizon_and_an_older_one_aligns_as_it_did(
        mount, ground_mount):
    ground = ground_mount
    assert ground.pivot == horizon(ground.reference) and mount.pivot is None
    again = Mount.from_state(ground.state())
    assert again.pivot == ground.pivot and again.ground
    older = mount.state()
    del older["pivot"]  # saved before the slide was fitted
    assert Mount.from_state(older).pivot is None


def test_a_clean_deployment_is_not_flagged_and_a_moved_one_is_once_judged(mount):
    rng = np.random.default_rng(3)
    clean, moved = MountTracker(mount), MountTracker(mount)
    for f in gray(road(rng, 200)):
        clean.update(f)
    assert not clean.moved and not clean.lost
    for f in gray(corrupt(road(rng, 200), "roll", 1)):
        moved.update(f)
    assert moved.moved and not moved.lost and abs(moved.move[2] - 5.0) < 1.0
    assert moved.correction() is not None
    moved.reset()  # a new deployment starts from nothing
    assert (moved.frames, moved.estimated, moved.moved) == (0, False, False)
    assert moved.mean is None and moved.correction() is None


def test_a_drive_s_last_frames_never_join_the_mount_s_mean(mount):
    """With a lag, a frame joins the running mean once that many more frames of its drive
    follow it: the frames before a drive's end (a departure, when it fails) never do."""
    state = mount.state()
    assert state["lag"] == 0
    state["lag"] = 5
    lagged = Mount.from_state(state)
    assert lagged.lag == 5 and Mount.from_state(lagged.state()).lag == 5
    del state["lag"]  # saved before the lag: every frame joins at once
    assert Mount.from_state(state).lag == 0
    rng = np.random.default_rng(7)
    short, long = gray(road(rng, 4)), gray(road(rng, 12))
    tracker = MountTracker(lagged)
    for f in short:
        tracker.update(f)
    tracker.end_drive()
    assert tracker.frames == 0 and tracker.mean is None  # a drive shorter than the lag
    for f in long:
        tracker.update(f)
    assert tracker.frames == 7 and np.allclose(tracker.mean, long[:7].mean(0))
    tracker.end_drive()
    tracker.update(short[0])
    assert tracker.frames == 7  # a new drive's first frame waits too
    assert np.allclose(joined([short, long], 5), long[:7].mean(0))
    assert np.allclose(joined([long], 0), long.mean(0))
    with pytest.raises(ValueError, match="longer than the mount's lag"):
        joined([short], 5)
    with pytest.raises(ValueError, match="lag must be >= 0"):
        Mount(lag=-1)


def test_a_moved_camera_is_found_through_a_lag():
    rng = np.random.default_rng(8)
    drives = [gray(road(rng, int(rng.integers(30, 60)))) for _ in range(30)]
    lagged = Mount(min_frames=20, every=5, memory=160, lag=10).fit(
        joined(drives[:10], 10), drives[10:], deployments=20)
    assert np.isfinite(lagged.thresholds).all()
    clean, moved = MountTracker(lagged), MountTracker(lagged)
    for _ in range(6):
        frames = road(rng, 40)
        for f in gray(frames):
            clean.update(f)
        for f in gray(corrupt(frames, "roll", 1)):
            moved.update(f)
        clean.end_drive()
        moved.end_drive()
    assert clean.frames == moved.frames == 6 * 30
    assert not clean.moved and moved.moved and abs(moved.move[2] - 5.0) < 1.0


def test_the_mount_round_trips_through_its_state_and_refuses_too_few_drives(mount):
    again = Mount.from_state(mount.state())
    assert np.array_equal(again.thresholds, mount.thresholds)
    assert np.array_equal(again.reference, mount.reference)
    again.thresholds[:] = 0.0  # a copy: the mount it was made from is unchanged
    again.reference[:] = 0.0
    assert mount.thresholds.min() >= Mount.floor.min() and mount.reference.max() > 0
    with pytest.raises(ValueError, match="at least 10 clean drives"):
        Mount(min_frames=20).fit(mount.reference, [np.zeros((5, S, S))] * 3)


def _monitor(mount, mode):
    import torch

    from safepred.calibration.calibrators import Calibrator
    from safepred.calibration.postprocess import PostProcessor
    from safepred.models import MonolithicSequence
    from safepred.monitor import SafetyMonitor

    torch.manual_seed(0)
    import dataclasses

    post = PostProcessor.of([Calibrator("none")] * 2, alarm=[0.0, 0.0])  # never an alarm
    post.mount = mount
    post.alarm.config = dataclasses.replace(post.alarm.config, mount=mode)  # as fitted
    mon = SafetyMonitor(MonolithicSequence(2, S, 2, latent_dim=8, hidden=8), [2, 4], 3, S, 2,
                        post)
    mon.configure(mount=mode)
    return mon


def test_a_moved_camera_is_an_alarm_that_says_why_unless_the_monitor_undoes_it(mount, tmp_path):
    rng = np.random.default_rng(4)
    frames = corrupt(road(rng, 120), "roll", 1)
    detect = _monitor(mount, "detect")
    outs = [detect.step(f, [0.0, 0.0]) for f in frames]
    assert not any(o["alarm"].any() for o in outs[2:mount.min_frames - 1])
    assert outs[-1]["mount_moved"] and outs[-1]["alarm"].all()
    assert "camera moved since training" in outs[-1]["reason"]
    # a new drive of the same deployment keeps what it learnt; a new deployment does not
    detect.new_episode()
    assert detect.tracker.moved
    detect.reset()
    assert detect.tracker.frames == 0 and not detect.tracker.moved
    # adapting: the move is undone, so no alarm is forced and the answers are those of
    # the unmoved view's
    adapt = _monitor(mount, "adapt")
    clean = _monitor(mount, "off")
    straight = road(np.random.default_rng(4), 120)
    a = [adapt.step(f, [0.0, 0.0]) for f in frames]
    c = [clean.step(f, [0.0, 0.0]) for f in straight]
    assert a[-1]["mount_moved"] and not a[-1]["alarm"].any() and a[-1]["reason"] == ""
    gap = np.abs(np.array([o["p_safe"] for o in a[-40:]]) -
                 np.array([o["p_safe"] for o in c[-40:]])).max()
    moved_off = _monitor(mount, "off")
    m = [moved_off.step(f, [0.0, 0.0]) for f in frames]
    worse = np.abs(np.array([o["p_safe"] for o in m[-40:]]) -
                   np.array([o["p_safe"] for o in c[-40:]])).max()
    assert gap < worse
    # a whole drive (``predict_episode``) answers as the loop does; the setting and the
    # fitted mount are saved with the model
    from safepred.monitor import SafetyMonitor

    loaded = SafetyMonitor.load(detect.save(tmp_path / "m.pt"))
    assert loaded.postprocessor.mount is not None and loaded.mount_mode == "detect"
    drive = loaded.predict_episode(frames, np.zeros((len(frames), 2), np.float32))
    steps = [loaded.step(f, [0.0, 0.0]) for f in frames][2:]
    assert np.array_equal(drive["alarm"], np.stack([s["alarm"] for s in steps]))
    assert np.allclose(drive["p_safe"], np.stack([s["p_safe"] for s in steps]), atol=1e-5)
    assert np.array_equal(drive["mount_moved"], [s["mount_moved"] for s in steps])


def test_a_drive_of_one_deployment_carries_the_mount_to_the_next_and_never_to_another(mount):
    mon = _monitor(mount, "detect")
    rng = np.random.default_rng(5)
    first, second = corrupt(road(rng, 60), "roll", 1), corrupt(road(rng, 15), "roll", 1)
    a = np.zeros((60, 2), np.float32)
    carried = mon.mount_tracker()
    mon.predict_episode(first, a, mount=carried)
    assert carried.moved
    later = mon.predict_episode(second, a[:15], mount=carried)
    assert later["mount_moved"].all() and later["alarm"].all()
    alone = mon.predict_episode(second, a[:15])  # its own deployment: too few frames
    assert not alone["mount_moved"].any()
    assert mon.tracker.frames == 0  # scoring recorded drives never moves the live monitor


@pytest.mark.parametrize("mode", ["detect", "adapt"])
@pytest.mark.parametrize("which", ["mount", "ground_mount"])
def test_the_runtime_on_the_car_checks_the_mount_as_the_torch_monitor_does(which, mode,
                                                                           tmp_path, request):
    from safepred.export import export
    from safepred.runtime import OnnxMonitor

    mount = request.getfixturevalue(which)
    mon = _monitor(mount, mode)
    rt = OnnxMonitor.load(export(mon, tmp_path / "bundle"))
    assert rt.mount_mode == mode and rt.postprocessor.mount is not None
    assert rt.postprocessor.mount.pivot == mount.pivot
    frames = corrupt(road(np.random.default_rng(6), 80), "shift", 1)
    moved = 0
    for f in frames:
        a, b = mon.step(f, [0.0, 0.0]), rt.step(f, [0.0, 0.0])
        assert a["status"] == b["status"] and a["reason"] == b["reason"]
        if a["status"] == "scored":
            assert np.array_equal(a["mount"], b["mount"]) and a["mount_moved"] == b["mount_moved"]
            assert np.array_equal(a["alarm"], b["alarm"])
            assert np.abs(a["p_safe"] - b["p_safe"]).max() < 1e-4
            moved += int(a["mount_moved"])
    assert moved > 20


def test_a_wrong_mount_setting_is_one_clear_error(mount):
    from safepred.calibration.alarm import MonitorConfig
    from safepred.errors import ConfigError

    with pytest.raises(ConfigError, match="monitor.mount must be one of"):
        MonitorConfig(mount="fix")
    mon = _monitor(mount, "detect")
    with pytest.raises(ConfigError, match="monitor.mount must be one of"):
        mon.configure(mount="fix")
    assert mon.mount_mode == "detect"
    # a model without a fitted mount (registered before it) checks nothing, whatever
    # the setting
    mon.postprocessor.mount = None
    mon.configure(mount="adapt")
    assert mon.mount_mode == "off" and mon.tracker is None and mon.mount_tracker() is None


def test_a_drive_with_a_moved_camera_adapts_its_normalisation_as_the_loop_does(mount):
    """With normalisation adapting as well, a whole drive's answers are the loop's: the
    frames a detected move forces to an alarm teach the statistics nothing in either."""
    for mode in ("detect", "adapt"):
        mon = _monitor(mount, mode)
        mon.set_adaptation("always")
        frames = corrupt(road(np.random.default_rng(7), 60), "roll", 1)
        a = np.zeros((60, 2), np.float32)
        drive = mon.predict_episode(frames, a)
        assert mon.norm is not None and drive["adapted"].any()
        mon.reset()
        steps = [mon.step(f, [0.0, 0.0]) for f in frames][2:]
        assert np.allclose(drive["p_safe"], np.stack([s["p_safe"] for s in steps]), atol=1e-5)
        assert np.array_equal(drive["alarm"], np.stack([s["alarm"] for s in steps]))


def test_only_a_camera_over_the_ground_lets_the_ground_slide(mount):
    from safepred.calibration.calibrators import Calibrator
    from safepred.calibration.postprocess import PostProcessor
    from safepred.engine import camera_geometry

    assert camera_geometry({"system": "donkey"}) == (True, 4 / 3)  # 160 x 120, squeezed
    assert camera_geometry({"system": "cartpole"}) == (False, 600 / 210)  # its band
    assert camera_geometry({"system": "nothing"}) == (False, 1.0)
    gym = {"system": "gymnasium", "config": {"system_kwargs": {
        "env_id": "Pendulum-v1", "safe": "tests.systems.test_gymnasium.upright"}}}
    assert camera_geometry(gym) == (False, 1.0)  # a 500 x 500 render
    gym["config"]["system_kwargs"]["ground_camera"] = True  # a gymnasium car says so
    gym["config"]["system_kwargs"]["crop"] = [0, 250, 0, 500]
    assert camera_geometry(gym) == (True, 2.0)
    rng = np.random.default_rng(7)
    clean = [gray(road(rng, 40)) for _ in range(12)]
    post = PostProcessor.of([Calibrator("none")] * 2, alarm=[0.5, 0.5])
    assert post.camera_aspect == 1.0  # no check: a square roll
    assert post.fit_mount(mount.reference, clean, aspect=4 / 3).camera_aspect == 4 / 3
    assert post.fit_mount(mount.reference, clean).mount.pivot is None
    assert post.fit_mount(mount.reference, clean, ground=True).mount.pivot is not None


def test_an_encoder_trained_for_a_moved_mount_rolls_as_its_camera():
    from safepred.engine import train_camera
    from safepred.models.predictors import make_encoder

    moving, still = make_encoder("vae", 16, 8, geometric=0.1), make_encoder("vae", 16, 8)
    train_camera(moving, {"system": "donkey"})
    train_camera(still, {"system": "donkey"})
    assert moving.camera_aspect == 4 / 3 and still.camera_aspect == 1.0
    assert repr(still) == repr(make_encoder("vae", 16, 8))  # its stage's key unchanged
    train_camera(None, {"system": "donkey"})  # a predictor without an encoder
