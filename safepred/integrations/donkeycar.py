"""``SafetyPart``: the monitor as a donkeycar part, in the car's own ``Vehicle`` loop.

In a ``manage.py`` (``drive``), after the pilot part::

    from safepred.integrations.donkeycar import SafetyPart
    safety = SafetyPart("bundle/", brake_on_alarm=True)
    V.add(safety, inputs=["cam/image_array", "pilot/angle", "pilot/throttle"],
          outputs=safety.outputs())        # safety/p_safe, lower, upper, alarm, pilot/throttle

``run(image_array, angle, throttle)`` takes the camera frame as donkeycar gives it (any
size: it is area-resized to the model's, as the training frames were; grey frames are
repeated to RGB) and the pilot's outputs, steps the monitor, and returns ``(p_safe,
lower, upper, alarm, throttle)`` for one horizon (the shortest unless ``horizon`` says
which): the calibrated chance of being safe k steps on, its conformal interval, whether
the alarm is raised, and the pilot's throttle, or 0 when ``brake_on_alarm`` is set and
the alarm is raised. ``all_horizons`` gives tuples over every horizon (the alarm: any of
them), ``flags`` appends ``shifted`` (the frame looks unlike the training frames),
``out_of_domain`` (frame or action outside what the model saw) and ``reason`` (why the
alarm was forced, "" when the model answered).

The part fails closed: whenever the model cannot vouch for the car the answer is an
alarm with P(safe) None and the interval (0, 1), and ``reason`` says why. That is so
until the window is full (the first m - 1 frames of a drive), without a camera frame or
a pilot action, for a frame the monitor refuses (the same frames as ``SafetyMonitor``,
with its message), and after any error. In threaded mode (``V.add(...,
threaded=True)``) ``update`` scores the newest frame in its own thread and
``run_threaded`` answers at once with the latest result, which counts as missing (an
alarm) once it is older than ``max_age`` seconds or ``max_lag`` loops (the watchdog);
if the scoring thread dies, every later loop says so and the brake stays on.

``model_uri`` is an exported bundle folder (``python -m safepred.export``: numpy and
onnxruntime only, what a Raspberry Pi or Jetson should run), a registered model
(``models:/safepred-donkey@champion``), a run's model or a monitor file (torch).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from safepred.errors import DataError
from safepred.inputs import scaled


def load_monitor(model_uri: str, threads: int = 1):
    """A bundle folder as an ``OnnxMonitor``; anything else through ``safepred.load``."""
    if Path(model_uri).is_dir():
        from safepred.runtime import OnnxMonitor

        return OnnxMonitor.load(model_uri, threads=threads)
    import safepred

    return safepred.load(model_uri)


def _weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) area weights: output cell i averages the input span it covers."""
    edges = np.arange(n_out + 1) * (n_in / n_out)
    lo, hi = edges[:-1, None], edges[1:, None]
    cells = np.arange(n_in)[None]
    overlap = np.clip(np.minimum(hi, cells + 1) - np.maximum(lo, cells), 0, None)
    return overlap / overlap.sum(1, keepdims=True)


def area_resize(frame: np.ndarray, size: int) -> np.ndarray:
    """An (H, W, 3) frame area-averaged to (size, size, 3), of the same dtype (uint8
    rounded): OpenCV's ``INTER_AREA`` (what the training frames were resized with) when
    OpenCV is installed, else the same area weights in numpy (within one grey level)."""
    if frame.shape[:2] == (size, size):
        return np.ascontiguousarray(frame)
    try:
        import cv2
    except ImportError:
        rows, cols = _weights(frame.shape[0], size), _weights(frame.shape[1], size)
        out = np.einsum("ih,hwc,jw->ijc", rows, frame.astype(np.float64), cols)
        if frame.dtype == np.uint8:
            return np.clip(np.rint(out), 0, 255).astype(np.uint8)
        return out.astype(frame.dtype)
    x = frame if frame.dtype == np.uint8 else frame.astype(np.float32)
    return cv2.resize(x, (size, size), interpolation=cv2.INTER_AREA).astype(frame.dtype)


class SafetyPart:
    """A donkeycar part around a safepred monitor (module doc).

    Args:
        model_uri: a bundle folder, a registered model URI, a run URI or a monitor file.
        horizon: the horizon (steps) whose answer ``run`` returns (None: the shortest whose
            alarm the model serves, ``monitor.alarm_horizons``).
        brake_on_alarm: return throttle 0 while the alarm is raised.
        all_horizons: p_safe, lower and upper as tuples over every horizon, the alarm any.
        flags: append ``shifted``, ``out_of_domain`` and ``reason`` to the outputs.
        prefix: the memory channels' prefix in ``outputs``.
        threads: onnxruntime threads for a bundle.
        max_age: threaded mode: an answer whose frame was handed in more than this many
            seconds ago counts as missing (None: no limit).
        max_lag: threaded mode: the same, in loops (None: no limit).
    """

    def __init__(self, model_uri: str, horizon: int | None = None, brake_on_alarm: bool = False,
                 all_horizons: bool = False, flags: bool = False, prefix: str = "safety",
                 threads: int = 1, max_age: float | None = 0.5, max_lag: int | None = 10
                 ) -> None:
        self.monitor = load_monitor(model_uri, threads)
        horizons = list(self.monitor.horizons)
        served = self.monitor.postprocessor.alarm.served
        if horizon is None:  # the shortest whose alarm the model serves
            horizon = min(k for k, on in zip(horizons, served or [True] * len(horizons),
                                             strict=True) if on)
        if horizon not in horizons:
            raise DataError(f"horizon {horizon} is not one the model predicts; choose from "
                            f"{horizons}")
        for name, limit in (("max_age", max_age), ("max_lag", max_lag)):
            if limit is not None and not limit > 0:
                raise DataError(f"{name} must be positive (or None: no watchdog), got "
                                f"{limit!r}")
        self.horizon, self.j = horizon, horizons.index(horizon)
        self.brake_on_alarm, self.all_horizons, self.flags = brake_on_alarm, all_horizons, flags
        self.prefix = prefix
        self.max_age, self.max_lag = max_age, max_lag
        self.loops = 0  # frames stepped (run, or the scoring thread)
        self.handed = 0  # loops of run_threaded
        self.reason = ""  # why the last answer was an alarm the model did not give
        self._latest: tuple | None = None  # (answer, loop, time its inputs were handed in)
        self._inputs: tuple | None = None
        self._dead: str | None = None
        self._lock = threading.Lock()
        self._busy = threading.Lock()
        self._fresh = threading.Event()
        self.on = True

    def outputs(self, throttle: str = "pilot/throttle") -> list[str]:
        """The memory channels of ``run``'s outputs, for ``V.add(..., outputs=...)``;
        ``throttle`` is the channel the (possibly zeroed) throttle goes to."""
        names = [f"{self.prefix}/{n}" for n in ("p_safe", "lower", "upper", "alarm")]
        names.append(throttle)
        if self.flags:
            names += [f"{self.prefix}/{n}" for n in ("shifted", "out_of_domain", "reason")]
        return names

    def _answer(self, out: dict, throttle: float | None) -> tuple:
        scored = out.get("status") == "scored"
        pick = slice(None) if self.all_horizons else self.j
        if scored:
            p, lo, hi = (np.asarray(out[k])[pick] for k in ("p_safe", "lower", "upper"))
            alarm = bool(np.any(out["alarm"]) if self.all_horizons else out["alarm"][self.j])
        else:  # unknown: no chance, the vacuous interval, the alarm
            k = len(self.monitor.horizons) if self.all_horizons else 1
            p, lo, hi, alarm = None, (0.0,) * k, (1.0,) * k, True
        if self.all_horizons:
            head = ((None,) * len(lo) if p is None else tuple(map(float, p)),
                    tuple(map(float, lo)), tuple(map(float, hi)), alarm)
        else:
            head = (None if p is None else float(p), float(np.ravel(lo)[0]),
                    float(np.ravel(hi)[0]), alarm)
        self.reason = str(out.get("reason", ""))
        brake = self.brake_on_alarm and alarm
        answer = (*head, 0.0 if brake else throttle)
        if not self.flags:
            return answer
        return answer + (bool(out.get("shifted", False)), bool(out.get("out_of_domain", False)),
                         self.reason)

    def _frame(self, image_array) -> np.ndarray:
        """The camera frame as the monitor takes it: RGB of the model's size, refused as
        ``SafetyMonitor`` refuses it (same dtypes and values, same message)."""
        frame = np.asarray(image_array)
        if frame.ndim == 2:
            frame = np.repeat(frame[..., None], 3, axis=2)
        if frame.ndim != 3 or frame.shape[2] != 3:
            raise DataError(f"image_array must be an (H, W, 3) RGB or (H, W) grey frame, got "
                            f"shape {frame.shape}")
        if frame.dtype != np.uint8:  # its dtype and values, as the monitor checks them
            scaled(frame[None])
        return area_resize(frame, self.monitor.image_size)

    def _step(self, image_array, angle, throttle) -> dict:
        """The monitor's answer to one loop's inputs, or an alarm saying why there is
        none; never raises."""
        try:
            if image_array is None:
                return self.monitor.skip("no camera frame")
            if angle is None or throttle is None:
                return self.monitor.skip("no pilot action (angle or throttle is None)")
            frame = self._frame(image_array)
            self.loops += 1
            return self.monitor.step(frame, [float(angle), float(throttle)])
        except Exception as exc:  # refused input or an internal error: fail closed, and
            # the window starts again so that no later answer spans the gap
            line = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
            if not isinstance(exc, DataError):
                return self.monitor.skip(f"error: {type(exc).__name__}: {line}", "error")
            return self.monitor.skip(line, "refused")

    def run(self, image_array, angle, throttle) -> tuple:
        """One loop: score the frame and the pilot's action (module doc)."""
        return self._answer(self._step(image_array, angle, throttle), throttle)

    def update(self) -> None:
        """Threaded mode: score the newest inputs ``run_threaded`` left, until shutdown."""
        try:
            while self.on:
                if not self._fresh.wait(0.05):
                    continue
                with self._lock:
                    inputs, self._inputs = self._inputs, None
                    self._fresh.clear()
                if inputs is not None:
                    with self._busy:
                        if not self.on:
                            return
                        out = self._step(*inputs[:3])
                    with self._lock:
                        self._latest = (out, *inputs[3:])
        except BaseException as exc:
            self._dead = f"{type(exc).__name__}: {str(exc)[:200]}"
            raise
        finally:
            if self.on and self._dead is None:
                self._dead = "it returned"

    def run_threaded(self, image_array, angle, throttle) -> tuple:
        """Threaded mode: hand the inputs to ``update`` and answer with the latest result
        (the brake applies to this loop's throttle); a missing, stale or dead answer is an
        alarm (module doc)."""
        now = time.monotonic()
        with self._lock:
            self.handed += 1
            self._inputs = (image_array, angle, throttle, self.handed, now)
            self._fresh.set()
            latest = self._latest
        if self._dead is not None:
            out = self.monitor.closed(f"the scoring thread died ({self._dead}); restart the "
                                      "part", "dead")
        elif latest is None:
            out = self.monitor.closed("no answer from the scoring thread yet", "missing")
        else:
            out, loop, at = latest
            lag, age = self.handed - loop, now - at
            if (self.max_lag is not None and lag > self.max_lag) or \
                    (self.max_age is not None and age > self.max_age):
                out = self.monitor.closed(f"stale answer ({lag} loops, {age:.2f} s old)",
                                          "stale")
        return self._answer(out, throttle)

    def shutdown(self) -> None:
        """Stop the threaded loop and end the monitor's episode."""
        self.on = False
        self._fresh.set()
        with self._busy:  # a step in flight finishes first
            self.monitor.new_episode()
