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
the alarm is raised. Until the monitor's window is full (the first m - 1 frames) the
chance and interval are None and the alarm is off. ``all_horizons`` gives tuples over
every horizon (the alarm: any of them), ``flags`` appends ``shifted`` (the frame looks
unlike the training frames) and ``out_of_domain`` (frame or action outside what the
model saw). In threaded mode (``V.add(..., threaded=True)``) ``update`` scores the newest
frame in its own thread and ``run_threaded`` returns the latest answer at once.

``model_uri`` is an exported bundle folder (``python -m safepred.export``: numpy and
onnxruntime only, what a Raspberry Pi or Jetson should run), a registered model
(``models:/safepred-donkey@champion``), a run's model or a monitor file (torch).
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from safepred.errors import DataError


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
    """An (H, W, 3) uint8 frame area-averaged to (size, size, 3): OpenCV's ``INTER_AREA``
    (what the training frames were resized with) when OpenCV is installed, else the same
    area weights in numpy (within one grey level of it)."""
    if frame.shape[:2] == (size, size):
        return np.ascontiguousarray(frame)
    try:
        import cv2
    except ImportError:
        rows, cols = _weights(frame.shape[0], size), _weights(frame.shape[1], size)
        out = np.einsum("ih,hwc,jw->ijc", rows, frame.astype(np.float64), cols)
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)
    return cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)


class SafetyPart:
    """A donkeycar part around a safepred monitor (module doc).

    Args:
        model_uri: a bundle folder, a registered model URI, a run URI or a monitor file.
        horizon: the horizon (steps) whose answer ``run`` returns (None: the shortest).
        brake_on_alarm: return throttle 0 while the alarm is raised.
        all_horizons: p_safe, lower and upper as tuples over every horizon, the alarm any.
        flags: append ``shifted`` and ``out_of_domain`` to the outputs.
        prefix: the memory channels' prefix in ``outputs``.
        threads: onnxruntime threads for a bundle.
    """

    def __init__(self, model_uri: str, horizon: int | None = None, brake_on_alarm: bool = False,
                 all_horizons: bool = False, flags: bool = False, prefix: str = "safety",
                 threads: int = 1) -> None:
        self.monitor = load_monitor(model_uri, threads)
        horizons = list(self.monitor.horizons)
        if horizon is None:
            horizon = min(horizons)
        if horizon not in horizons:
            raise DataError(f"horizon {horizon} is not one the model predicts; choose from "
                            f"{horizons}")
        self.horizon, self.j = horizon, horizons.index(horizon)
        self.brake_on_alarm, self.all_horizons, self.flags = brake_on_alarm, all_horizons, flags
        self.prefix = prefix
        self.loops = 0
        self._latest: tuple | None = None
        self._inputs: tuple | None = None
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
            names += [f"{self.prefix}/shifted", f"{self.prefix}/out_of_domain"]
        return names

    def _answer(self, out: dict | None, throttle: float | None) -> tuple:
        if out is None:
            head = (None, None, None, False)
            flags = (False, False)
        else:
            pick = slice(None) if self.all_horizons else self.j
            p, lo, hi = (np.asarray(out[k])[pick] for k in ("p_safe", "lower", "upper"))
            alarm = bool(np.any(out["alarm"]) if self.all_horizons else out["alarm"][self.j])
            if self.all_horizons:
                head = (tuple(map(float, p)), tuple(map(float, lo)), tuple(map(float, hi)), alarm)
            else:
                head = (float(p), float(lo), float(hi), alarm)
            flags = (bool(out.get("shifted", False)), bool(out.get("out_of_domain", False)))
        brake = self.brake_on_alarm and head[3]
        answer = (*head, 0.0 if brake else throttle)
        return answer + flags if self.flags else answer

    def _step(self, image_array, angle, throttle) -> dict | None:
        if image_array is None:  # the camera has no frame yet
            return None
        frame = np.asarray(image_array)
        if frame.ndim == 2:
            frame = np.repeat(frame[..., None], 3, axis=2)
        if frame.ndim != 3 or frame.shape[2] != 3:
            raise DataError(f"image_array must be an (H, W, 3) RGB or (H, W) grey frame, got "
                            f"shape {frame.shape}")
        if frame.dtype != np.uint8:
            frame = np.clip(frame, 0, 255).astype(np.uint8)
        action = [0.0 if angle is None else float(angle),
                  0.0 if throttle is None else float(throttle)]
        self.loops += 1
        return self.monitor.step(area_resize(frame, self.monitor.image_size), action)

    def run(self, image_array, angle, throttle) -> tuple:
        """One loop: score the frame and the pilot's action (module doc)."""
        return self._answer(self._step(image_array, angle, throttle), throttle)

    def update(self) -> None:
        """Threaded mode: score the newest inputs ``run_threaded`` left, until shutdown."""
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
                    out = self._step(*inputs)
                with self._lock:
                    self._latest = out

    def run_threaded(self, image_array, angle, throttle) -> tuple:
        """Threaded mode: hand the inputs to ``update`` and answer with the latest result
        (the brake applies to this loop's throttle)."""
        with self._lock:
            self._inputs = (image_array, angle, throttle)
            self._fresh.set()
            out = self._latest
        return self._answer(out, throttle)

    def shutdown(self) -> None:
        """Stop the threaded loop and end the monitor's episode."""
        self.on = False
        self._fresh.set()
        with self._busy:  # a step in flight finishes first
            self.monitor.reset()
