"""The donkeycar part inside donkeycar 5.1.0's own Vehicle loop, fed by a tub that donkeycar
recorded: outputs every loop, the brake on alarm, threaded mode and a clean shutdown."""

import numpy as np
import pytest

from safepred.errors import DataError
from safepred.export import export
from safepred.integrations.donkeycar import SafetyPart, _weights, area_resize

vehicle = pytest.importorskip("donkeycar.vehicle")
tub_v2 = pytest.importorskip("donkeycar.parts.tub_v2")

INPUTS = ["cam/image_array", "user/angle", "user/throttle"]


def _tub(path, fresh) -> int:
    """Fresh drives, upscaled to donkeycar's 160x120 camera, written by donkeycar's Tub."""
    import cv2

    tub = tub_v2.Tub(str(path), inputs=INPUTS, types=["image_array", "float", "float"])
    n = 0
    for name in fresh.names():
        ep = fresh.load(name)
        for frame, (angle, throttle) in zip(ep.images, ep.actions, strict=True):
            big = cv2.resize(np.asarray(frame), (160, 120), interpolation=cv2.INTER_NEAREST)
            tub.write_record({"cam/image_array": big, "user/angle": float(angle),
                              "user/throttle": float(throttle)})
            n += 1
    tub.close()
    return n


class Recorder:
    """A part that keeps every loop's channels."""

    def __init__(self) -> None:
        self.rows = []

    def run(self, *values):
        self.rows.append(values)


@pytest.fixture(scope="module")
def car(fitted_model, tmp_path_factory):
    root = tmp_path_factory.mktemp("car")
    bundle = export(fitted_model.monitor, root / "bundle")
    return root, bundle, _tub(root / "tub", fitted_model.fresh)


class Player:
    """A part that plays a tub back through donkeycar's own reader, one record per loop."""

    def __init__(self, path) -> None:
        from PIL import Image

        tub = tub_v2.Tub(str(path), read_only=True)
        self.records = [(np.asarray(Image.open(tub.images_base_path + "/" +
                                               r["cam/image_array"])),
                         r["user/angle"], r["user/throttle"]) for r in tub]
        tub.close()
        self.i = 0

    def run(self):
        if self.i >= len(self.records):
            return None, None, None
        self.i += 1
        return self.records[self.i - 1]


@pytest.mark.parametrize("source", ["bundle", "registered"])
def test_the_part_answers_every_loop_and_brakes_on_alarm(car, fitted_model, source,
                                                         monkeypatch):
    root, bundle, n = car
    if source == "registered":
        monkeypatch.setenv("MLFLOW_TRACKING_URI", fitted_model.store)
    uri = str(bundle) if source == "bundle" else "models:/safepred-donkey@champion"
    part = SafetyPart(uri, brake_on_alarm=True, flags=True)
    V = vehicle.Vehicle()
    V.add(Player(root / "tub"), outputs=INPUTS)
    V.add(part, inputs=INPUTS, outputs=part.outputs("throttle"))
    rec = Recorder()
    V.add(rec, inputs=["user/throttle", *part.outputs("throttle")])
    loops, _ = V.start(rate_hz=1000, max_loop_count=n)
    assert loops == n and len(rec.rows) == n and part.loops == n
    m = part.monitor.window
    alarms = 0
    for i, (given, p, lo, hi, alarm, throttle, shifted, ood, why) in enumerate(rec.rows):
        if i < m - 1:  # the window is not full yet: no chance, an alarm, the brake on
            assert p is None and (lo, hi) == (0.0, 1.0) and alarm is True and throttle == 0.0
            assert why == f"warming up: {i + 1} of {m} frames"
            continue
        assert 0 <= lo <= p <= hi <= 1 and isinstance(alarm, bool)
        assert isinstance(shifted, bool) and (alarm or not ood)  # outside: always an alarm
        assert bool(why) == ood  # an alarm forced by the domain says which rule
        assert throttle == (0.0 if alarm else given)
        alarms += alarm
    assert 0 < alarms < n  # the brake was exercised both ways on these drives
    assert not part.on and len(part.monitor._latents) == 0  # shut down: the episode ended


def test_threaded_mode_answers_with_the_latest_result_and_stops(car):
    root, bundle, n = car
    part = SafetyPart(str(bundle), horizon=6, all_horizons=True)
    V = vehicle.Vehicle()
    V.add(Player(root / "tub"), outputs=INPUTS)
    V.add(part, inputs=INPUTS, outputs=part.outputs("throttle"), threaded=True)
    rec = Recorder()
    V.add(rec, inputs=part.outputs("throttle"))
    V.start(rate_hz=50, max_loop_count=40)
    answered = [r for r in rec.rows if r[0][0] is not None]
    assert len(rec.rows) == 40 and answered, "the threaded part never answered"
    assert all(r[3] is True and r[0] == (None, None) for r in rec.rows
               if r[0][0] is None)  # no answer: an alarm
    assert all(len(r[0]) == 2 and all(0 <= p <= 1 for p in r[0]) for r in answered)
    assert not part.on and V.parts[1]["thread"].join(1) is None
    assert not V.parts[1]["thread"].is_alive()


def test_bad_settings_and_frames_get_one_clear_error(car):
    _, bundle, _ = car
    with pytest.raises(DataError, match=r"horizon 7 is not one the model predicts; choose "
                                        r"from \[3, 6\]"):
        SafetyPart(str(bundle), horizon=7)
    for limit in ({"max_age": 0}, {"max_lag": -1}):
        with pytest.raises(DataError, match="must be positive"):
            SafetyPart(str(bundle), **limit)
    part = SafetyPart(str(bundle), flags=True)
    # in the car's loop a refused frame is an alarm that says why, never an exception
    p, lo, hi, alarm, throttle, _, _, why = part.run(np.zeros((120, 160, 4), np.uint8), 0.0,
                                                     0.3)
    assert (p, lo, hi, alarm, throttle) == (None, 0.0, 1.0, True, 0.3)
    assert why.startswith("image_array must be an")
    assert part.run(None, 0.0, 0.3)[3:] == (True, 0.3, False, False, "no camera frame")
    assert part.run(np.zeros((120, 160, 3), np.uint8), None, 0.3)[-1].startswith(
        "no pilot action")
    grey = part.run(np.zeros((120, 160), np.uint8), 0.0, 0.3)  # grey: repeated to RGB
    assert grey[4] == 0.3 and grey[-1] == f"warming up: 1 of {part.monitor.window} frames"


def test_the_numpy_resize_matches_opencvs_area_resize():
    import cv2

    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    rows, cols = _weights(120, 32), _weights(160, 32)
    ours = np.clip(np.rint(np.einsum("ih,hwc,jw->ijc", rows, frame.astype(float), cols)),
                   0, 255).astype(np.uint8)
    theirs = cv2.resize(frame, (32, 32), interpolation=cv2.INTER_AREA)
    assert np.abs(ours.astype(int) - theirs).max() <= 1
    assert np.array_equal(area_resize(frame, 32), theirs)


def _threaded(part):
    import threading

    thread = threading.Thread(target=part.update, daemon=True)
    thread.start()
    return thread


def _wait_for(part, inputs, until, tries=400):
    """Call run_threaded with ``inputs`` until ``until(answer)`` holds (the thread's
    answers come one loop late)."""
    import time

    for _ in range(tries):
        answer = part.run_threaded(*inputs)
        if until(answer):
            return answer
        time.sleep(0.01)
    raise AssertionError(f"never reached: last answer {answer}")


def test_a_threaded_part_fails_closed_after_a_bad_input_a_dead_thread_or_a_stale_answer(
        car, fitted_model):
    """The probe of issue 47: a NaN angle used to end the scoring thread, after which a
    black camera came out alarm False with the throttle passed through."""
    _, bundle, _ = car
    part = SafetyPart(str(bundle), brake_on_alarm=True, flags=True)
    thread = _threaded(part)
    frames = np.asarray(fitted_model.fresh.load(0).images)
    try:
        bad = _wait_for(part, (frames[0], float("nan"), 0.3),
                        lambda a: a[-1].startswith("actions contain NaN"))
        assert bad[3] is True and bad[4] == 0.0  # an alarm, the brake on
        black = np.zeros((120, 160, 3), np.uint8)
        out = _wait_for(part, (black, 0.1, 0.3), lambda a: a[-1] and "NaN" not in a[-1])
        assert out[3] is True and out[4] == 0.0 and thread.is_alive()
        # a dead scoring thread: every later loop says so and keeps the brake on
        part._step = lambda *a: (_ for _ in ()).throw(SystemExit("worker killed"))
        dead = _wait_for(part, (frames[1], 0.1, 0.3), lambda a: "died" in a[-1])
        thread.join(2)
        assert not thread.is_alive()
        for _ in range(3):
            again = part.run_threaded(frames[2], 0.1, 0.3)
            assert again[3] is True and again[4] == 0.0 and "worker killed" in again[-1]
        assert "SystemExit: worker killed" in dead[-1]
    finally:
        part.shutdown()


def test_a_slow_scoring_thread_gives_stale_answers_as_alarms(car, fitted_model):
    import time

    _, bundle, _ = car
    part = SafetyPart(str(bundle), brake_on_alarm=True, flags=True, max_age=0.05)
    step = part.monitor.step

    def slow(*args, **kwargs):
        time.sleep(0.2)
        return step(*args, **kwargs)

    part.monitor.step = slow
    thread = _threaded(part)
    frames = np.asarray(fitted_model.fresh.load(0).images)
    try:
        first = part.run_threaded(frames[0], 0.1, 0.3)
        assert first[3] is True and first[-1] == "no answer from the scoring thread yet"
        stale = _wait_for(part, (frames[1], 0.1, 0.3), lambda a: a[-1].startswith("stale"))
        assert stale[3] is True and stale[4] == 0.0 and stale[0] is None
    finally:
        part.shutdown()
        thread.join(2)


def test_the_part_takes_and_refuses_exactly_the_frames_the_monitor_does(car, fitted_model):
    """Float frames in [0, 1] are scored as the same uint8 frames are (they were clipped
    to black before); other floats and NaN are refused with the monitor's own message."""
    from safepred.monitor import SafetyMonitor

    _, bundle, _ = car
    frames = np.asarray(fitted_model.fresh.load(0).images)
    as_uint8 = SafetyPart(str(bundle), flags=True)
    as_float = SafetyPart(str(bundle), flags=True)
    for f in frames[:6]:
        a, b = as_uint8.run(f, 0.1, 0.3), as_float.run(f / 255.0, 0.1, 0.3)
        assert a[-1] == b[-1]
        if a[0] is not None:
            assert abs(a[0] - b[0]) < 1e-5
    mon = SafetyMonitor.load(fitted_model.monitor_file)
    for bad in (frames[0] * 1.0, np.full(frames[0].shape, np.nan), frames[0].astype(np.int32)):
        with pytest.raises(DataError) as err:
            mon.step(bad, [0.1, 0.3])
        answer = as_float.run(bad, 0.1, 0.3)
        assert answer[3] is True and answer[-1] == str(err.value)


def test_no_answer_of_the_part_spans_a_gap_in_the_camera(car, fitted_model):
    """Two frames, then 50 loops without one: the next frame starts a new window (it used
    to be scored with frames 50 loops old)."""
    _, bundle, _ = car
    part = SafetyPart(str(bundle), flags=True)
    frames = np.asarray(fitted_model.fresh.load(0).images)
    for f in frames[:part.monitor.window - 1]:
        part.run(f, 0.1, 0.3)
    for _ in range(50):
        assert part.run(None, 0.1, 0.3)[3] is True
    after = part.run(frames[5], 0.1, 0.3)
    assert after[0] is None and after[3] is True and after[-1].startswith("warming up: 1 of")
