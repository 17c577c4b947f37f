"""``MonitorLoop``: what a safety monitor does around its networks, in numpy alone.

A monitor checks its inputs, keeps the rolling window of the last m frames' latents and
actions, marks steps outside the model's valid input domain, applies the fitted
``PostProcessor``, and resolves its own predictions k steps later from the robot's safety
(what the online intervals and the online recalibration learn from). None of that needs
torch, so it lives here once, and a monitor is this loop plus a backend that runs the
networks: ``SafetyMonitor`` (torch, with MEMO and saving) and ``safepred.runtime.
OnnxMonitor`` (onnxruntime, for the car). A backend implements ``_encode`` (frames to
latents), ``_chances`` (windows of latents to raw P(safe)), ``_image_chances`` (for a
predictor without an encoder) and, to adapt normalisation in ``step``, ``_observe``.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from safepred.calibration.online import OnlineAlarm, OnlineBounds, OnlineConfig, OnlineRecalibration
from safepred.calibration.postprocess import PostProcessor
from safepred.errors import DataError


class MonitorLoop:
    """The backend-free part of a monitor (module doc).

    Args:
        horizons, window, image_size, action_dim: what the model's inputs and outputs are.
        postprocessor: the fitted ``PostProcessor`` (None: raw scores, no bounds, alarms
            at P(safe) <= 0.5).
        info: what the model is (system, label mode, ...).
        encoded: whether the predictor encodes each frame on its own (it has an encoder),
            so a window is scored from cached latents.
    """

    def __init__(self, horizons: list[int], window: int, image_size: int, action_dim: int,
                 postprocessor: PostProcessor | None = None,
                 info: dict[str, Any] | None = None, encoded: bool = True) -> None:
        self.horizons, self.window = list(horizons), int(window)
        self.image_size, self.action_dim = int(image_size), int(action_dim)
        self.postprocessor = postprocessor or PostProcessor()
        self.info = dict(info or {})
        self.label = self.info.get("label", "at")
        self.encoded = encoded
        self.online: OnlineBounds | None = None
        self.recalibration: OnlineRecalibration | None = None
        self.online_alarm: OnlineAlarm | None = None
        #: normalisation adaptation in ``step`` (``off`` / ``always`` / ``shifted``) and
        #: MEMO (``off`` unless the backend supports it)
        self.adapt, self.memo_mode = "off", "off"
        self._lost = False
        self._frames: deque = deque(maxlen=self.window)
        self._latents: deque = deque(maxlen=self.window)
        self._actions: deque = deque(maxlen=self.window)
        self._outside: deque = deque(maxlen=self.window)
        self._t = 0
        self._last_unsafe = -1
        self._pending: list[deque] = [deque() for _ in self.horizons]

    # ------------------------------------------------------------------ the backend's part

    def _encode(self, frames: np.ndarray) -> np.ndarray:
        """Latents (N, D) float32 of frames (N, 3, S, S) float32 in [0, 1]."""
        raise NotImplementedError

    def _chances(self, latents: np.ndarray, actions: np.ndarray, memo: np.ndarray
                 ) -> np.ndarray:
        """Raw P(safe) (B, K) of windows of latents (B, m, D) and actions (B, m, A); the
        windows ``memo`` (B,) marks go through MEMO first (backends that have it)."""
        raise NotImplementedError

    def _image_chances(self, images: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Raw P(safe) (B, K) of windows of frames (B, m, 3, S, S) (no encoder)."""
        raise NotImplementedError

    @property
    def _adapting(self) -> bool:
        """Whether ``step`` can adapt the encoder's normalisation (``_observe``)."""
        return False

    def _observe(self, frame: np.ndarray) -> None:
        """Let one frame (3, S, S) move the normalisation statistics."""

    def _adapted_frames(self) -> int:
        """How many frames have moved the normalisation statistics."""
        return 0

    def _reset_adaptation(self) -> None:
        """The fitted normalisation statistics again."""

    # ------------------------------------------------------------------ parts

    @property
    def bounds(self):
        """The deployed conformal bounds per horizon (None without any)."""
        return self.postprocessor.bounds

    @property
    def calibrators(self):
        """The calibrator per horizon (empty when uncalibrated)."""
        return self.postprocessor.calibration.calibrators

    @property
    def shift(self):
        """The shift score (None without an encoder)."""
        return self.postprocessor.shift

    @property
    def threshold(self) -> float:
        return self.postprocessor.threshold

    def enable_online(self, config: OnlineConfig | None = None) -> OnlineBounds:
        """Adapt the intervals (with ``recalibrate`` the chance, with ``alarm`` the alarm
        thresholds) to drift from the monitor's own delayed outcomes (see
        ``calibration.online``); returns the online intervals' state (reset, with the
        rest, by ``reset_deployment``)."""
        if not self.bounds:
            raise DataError("online intervals need the fitted conformal bounds")
        config = config or OnlineConfig(enabled=True)
        self.online = OnlineBounds(self.bounds, config=config)
        self.recalibration = OnlineRecalibration(len(self.horizons), config) \
            if config.recalibrate else None
        fitted = self.postprocessor.alarm.thresholds_for(len(self.horizons))
        self.online_alarm = OnlineAlarm(fitted, self.horizons, config) \
            if config.alarm else None
        return self.online

    # ------------------------------------------------------------------ inputs

    def _images(self, images: np.ndarray) -> np.ndarray:
        """Validated frames (B, m, 3, H, W) float32 in [0, 1]: uint8 0..255, or float in
        [0, 1]."""
        x = np.asarray(images)
        want = (self.window, self.image_size, self.image_size, 3)
        if x.ndim != 5 or x.shape[1:] != want:
            if x.ndim == 5 and x.shape[1] != self.window:
                fix = f"each window holds the last {self.window} frames of a drive"
            elif x.ndim == 5 and x.shape[4] != 3:
                fix = "frames are RGB, channels last (H, W, 3)"
            elif x.ndim == 5:
                fix = f"resize frames to {self.image_size}x{self.image_size}"
            else:
                fix = "a batch of windows: (windows, frames, height, width, 3)"
            raise DataError(f"images must have shape (B, {', '.join(map(str, want))}), got "
                            f"{x.shape}; {fix}")
        return self._scaled(x).transpose(0, 1, 4, 2, 3)

    @staticmethod
    def _scaled(x: np.ndarray) -> np.ndarray:
        """Frames as float32 in [0, 1] (uint8 divided by 255; floats checked)."""
        if x.dtype == np.uint8:
            return np.divide(x, np.float32(255.0), dtype=np.float32)
        if not np.issubdtype(x.dtype, np.floating):
            raise DataError(f"images must be uint8 (0..255) or float in [0, 1], got dtype "
                            f"{x.dtype}; convert with images.astype(np.uint8)")
        if not np.isfinite(x).all():
            raise DataError("images contain NaN or inf")
        if x.size and (x.min() < 0.0 or x.max() > 1.0):
            raise DataError(f"float images must lie in [0, 1], got values in [{x.min():.3g}, "
                            f"{x.max():.3g}]; pass uint8 frames or divide by 255")
        return np.array(x, np.float32)

    @staticmethod
    def _checked_actions(actions: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        """Validated finite float32 actions of ``shape`` (a copy: inputs may be read-only)."""
        try:
            a = np.array(actions, np.float32)
        except (TypeError, ValueError) as exc:
            raise DataError(f"actions must be numbers, got {actions!r:.80}") from exc
        if a.shape != shape:
            want = ", ".join(map(str, shape))
            if len(shape) == 3 and a.ndim == 3 and a.shape[1:] == shape[1:]:
                raise DataError(f"actions must have shape ({want}): one row per window of "
                                f"images ({shape[0]}), got {a.shape[0]}")
            raise DataError(f"actions must have shape ({want}), got {a.shape}")
        if not np.isfinite(a).all():
            raise DataError("actions contain NaN or inf; a monitor never scores a window "
                            "whose actions are unknown")
        return a

    def _in_domain(self, gray: np.ndarray, actions: np.ndarray,
                   adapted: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Per step (n,), whether its frame (grey, (n, H, W) in [0, 1]: its mean intensity
        and ``sharpness``) or action lies outside the model's valid input domain, and the
        actions clipped into it; ``adapted``: the frame is encoded with normalisation
        adapted to the stream (``step`` only), which accepts a wider range of exposure."""
        domain = self.postprocessor.domain
        if domain is None or not domain.fitted:
            return np.zeros(int(np.prod(actions.shape[:-1])), bool), actions
        flat = actions.reshape(-1, actions.shape[-1])
        g = np.asarray(gray).reshape(-1, *np.shape(gray)[-2:])
        sharp = domain.frame_sharpness(g) if domain.judges_blur else None
        outside = domain.outside(g.mean((1, 2)), flat, adapted, sharp)
        clipped = np.asarray(domain.clip(flat), np.float32).reshape(actions.shape)
        return outside, clipped

    def _memo_windows(self, last: np.ndarray) -> np.ndarray:
        """Which windows (B,) MEMO adapts, given their last frames' latents (B, D)."""
        memo = np.zeros(len(last), bool)
        if self.memo_mode == "always":
            memo[:] = True
        elif self.memo_mode == "shifted" and self.shift is not None and self.shift.fitted:
            memo = self.shift.score(last) > self.shift.threshold
        return memo

    def _finish(self, raw: np.ndarray, latents: np.ndarray | None = None,
                outside: np.ndarray | None = None) -> dict[str, np.ndarray]:
        raw = np.asarray(raw, np.float64)
        if not np.isfinite(raw).all():
            raise DataError("the predictor returned NaN or inf for an input inside its "
                            "domain; its weights are corrupt: reload or retrain the model")
        return self.postprocessor(raw, self.online, latents, outside, self.recalibration,
                                  self.online_alarm)

    @staticmethod
    def _adapted(out: dict[str, np.ndarray], memo: np.ndarray) -> dict[str, np.ndarray]:
        if memo.any():
            out["adapted"] = out.get("adapted", np.zeros(len(memo), bool)) | memo
        return out

    # ------------------------------------------------------------------ scoring

    def predict(self, images: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
        """Per-window results, each (B, K) over ``self.horizons``."""
        x = self._images(images)
        a = self._checked_actions(actions, (x.shape[0], self.window, self.action_dim))
        outside, a = self._in_domain(x.mean(2), a)
        outside = outside.reshape(len(x), -1).any(1)
        if not self.encoded:
            return self._finish(self._image_chances(x, a), outside=outside)
        z = self._encode(x.reshape(-1, *x.shape[2:])).reshape(len(x), self.window, -1)
        memo = self._memo_windows(z[:, -1])
        out = self._finish(self._chances(z, a, memo), z[:, -1], outside)
        return self._adapted(out, memo)

    def predict_episode(self, images: np.ndarray, actions: np.ndarray, batch: int = 512
                        ) -> dict[str, np.ndarray]:
        """Results for every window of one drive, those ending at steps m-1..T-1, each
        (T-m+1, K). Each frame is encoded once (not once per window it appears in) and the
        head runs over windows of the cached latents."""
        m = self.window
        frames = np.asarray(images)
        if frames.ndim != 4 or frames.shape[1:] != (self.image_size, self.image_size, 3):
            raise DataError(f"images must have shape (T, {self.image_size}, {self.image_size}, "
                            f"3), got {frames.shape}")
        a = self._checked_actions(actions, (len(frames), self.action_dim))
        if len(frames) < m:
            return {}
        scale = 255.0 if frames.dtype == np.uint8 else 1.0
        step_outside, a = self._in_domain(frames.mean(-1) / scale, a)
        outside = np.lib.stride_tricks.sliding_window_view(step_outside, m).any(1)
        aw = np.moveaxis(np.lib.stride_tricks.sliding_window_view(a, m, axis=0), -1, 1)
        parts = []
        if not self.encoded:
            win = np.moveaxis(np.lib.stride_tricks.sliding_window_view(frames, m, axis=0), -1, 1)
            for i in range(0, len(win), batch):
                parts.append(self._image_chances(self._images(win[i:i + batch]),
                                                 np.ascontiguousarray(aw[i:i + batch])))
            return self._finish(np.concatenate(parts), outside=outside)
        z = np.concatenate([self._encode(self._scaled(frames[i:i + batch]).transpose(0, 3, 1, 2))
                            for i in range(0, len(frames), batch)])
        zw = np.moveaxis(np.lib.stride_tricks.sliding_window_view(z, m, axis=0), -1, 1)
        memos = []
        for i in range(0, len(zw), batch):
            memo = self._memo_windows(zw[i:i + batch, -1])
            parts.append(self._chances(np.ascontiguousarray(zw[i:i + batch]),
                                       np.ascontiguousarray(aw[i:i + batch]), memo))
            memos.append(memo)
        out = self._finish(np.concatenate(parts), z[m - 1:], outside)
        return self._adapted(out, np.concatenate(memos))

    # ------------------------------------------------------------------ the loop

    def reset(self) -> None:
        """Start a new episode: clears the rolling window and the predictions still waiting
        for their outcome (their episode ended; use ``end_episode`` to resolve them). The
        online intervals keep adapting across episodes (``reset_deployment`` resets them),
        and so do the normalisation statistics unless ``monitor.adapt_reset`` is
        ``episode``."""
        if self.postprocessor.alarm.config.adapt_reset == "episode":
            self._reset_adaptation()
            self._lost = False
        self._frames.clear()
        self._latents.clear()
        self._actions.clear()
        self._outside.clear()
        for pending in self._pending:
            pending.clear()
        self._last_unsafe = self._t - 1

    def reset_deployment(self) -> None:
        """A new deployment: a new episode, and the online intervals back to the fitted ones."""
        self.reset()
        if self.online is not None:
            self.online.reset()
        if self.recalibration is not None:
            self.recalibration.reset()
        if self.online_alarm is not None:
            self.online_alarm.reset()
        self._reset_adaptation()
        self._lost = False

    def end_episode(self, failure: bool) -> None:
        """The episode ended: after a failure every waiting prediction's outcome is unsafe
        (a failure is absorbing); after a time limit they are unknown and dropped."""
        if failure:
            for j, pending in enumerate(self._pending):
                for _, g, p, passed in pending:
                    self._learn(j, g, p, passed, 0.0)
        self.reset()

    def _learn(self, j: int, g: float, p: float, passed: bool, outcome: float) -> None:
        """One resolved prediction: served chance ``g``, fitted chance ``p``, whether the
        tracked alarm threshold let it pass."""
        if self.online is not None:
            self.online.update(j, g, outcome)
        if self.recalibration is not None:
            self.recalibration.update(j, p, outcome)
        if self.online_alarm is not None and outcome < 0.5:
            self.online_alarm.update(j, passed)

    def _resolve(self, safe: bool) -> None:
        """Record this step's safety and resolve the predictions whose horizon it ends."""
        if not safe:
            self._last_unsafe = self._t
        for j, k in enumerate(self.horizons):
            pending = self._pending[j]
            while pending and pending[0][0] + k <= self._t:
                i, g, p, passed = pending.popleft()
                if self.label == "through":
                    outcome = float(self._last_unsafe < i)  # safe over [i, i + k]
                else:
                    outcome = float(safe)
                self._learn(j, g, p, passed, outcome)

    def step(self, frame: np.ndarray, action: np.ndarray, safe: bool | None = None
             ) -> dict[str, np.ndarray] | None:
        """Push one frame and action; returns results (K,) once the window is full.

        ``safe``: whether the robot is safe at this step, when it knows; the predictions
        made k steps ago are then resolved (what the online intervals learn from).
        """
        f = np.asarray(frame)
        want = (self.image_size, self.image_size, 3)
        if f.shape != want:
            raise DataError(f"frame must have shape {want}, got {f.shape}; resize frames to "
                            f"{self.image_size}x{self.image_size}")
        x = self._scaled(f[None]).transpose(0, 3, 1, 2)
        a = self._checked_actions(np.reshape(action, -1), (self.action_dim,))
        self._t += 1
        if safe is not None:
            self._resolve(bool(safe))
        outside, a = self._in_domain(x.mean(1), a[None], adapted=self._adapting)
        self._outside.append(bool(outside[0]))
        self._actions.append(a[0])
        z = None
        if self.encoded:
            if self._adapting and (self.adapt == "always" or self._lost):
                self._observe(x[0])
            z = self._encode(x)
            self._latents.append(z[0])
        else:
            self._frames.append(x[0])
        if len(self._actions) < self.window:
            return None
        a = np.stack(tuple(self._actions))[None]
        memo = False
        if self.encoded:  # as in predict: MEMO where the window's own last frame says so
            memo = bool(self._memo_windows(z)[0])
            raw = self._chances(np.stack(tuple(self._latents))[None], a, np.array([memo]))
        else:
            raw = self._image_chances(np.stack(tuple(self._frames))[None], a)
        out = self._finish(raw, z, np.array([any(self._outside)]))
        if self._adapting or self.memo_mode != "off":
            self._lost = bool(out.get("shifted", np.zeros(1, bool))[0])
            moved = memo or (self._adapting and self._adapted_frames() > 0)
            out["adapted"] = out.get("adapted", np.zeros(1, bool)) | moved
        fitted = out.get("p_fitted", out["p_safe"])
        passed = np.zeros(len(self.horizons), bool)
        if self.online_alarm is not None:  # the tracked threshold's own verdict, before a
            # shifted or out-of-domain window's alarm overrides it (module doc of online)
            scores = self.postprocessor.alarm_scores(out["p_safe"], out["lower"])
            passed = ~self.online_alarm(scores)[0]
        for j, pending in enumerate(self._pending):
            pending.append((self._t, float(out["p_safe"][0, j]), float(fitted[0, j]),
                            bool(passed[j])))
        return {k: v[0] for k, v in out.items()}
