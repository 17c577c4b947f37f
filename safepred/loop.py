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

The loop fails closed. ``step`` answers on every frame: until the window is full
(``status`` ``warming_up``) and after any internal error (``error``; the window then
starts again) the answer is an alarm at every horizon with P(safe) unknown (nan), the
vacuous interval [0, 1] and a ``reason``; malformed input (a wrong shape, NaN) is refused
with one ``DataError`` line, which a front end in the robot's loop (the donkeycar part)
turns into such an alarm. Only frames inside the valid input domain move the adapted
normalisation statistics. ``new_episode`` starts an episode and keeps what the deployment
learnt (the adapted statistics unless ``monitor.adapt_reset`` is ``episode``, the online
intervals); ``reset`` returns everything to the fitted model.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from typing import Any

import numpy as np

from safepred.adaptation.domain import still_runs
from safepred.adaptation.mount import MountTracker
from safepred.calibration.alarm import Debounce
from safepred.calibration.online import OnlineAlarm, OnlineBounds, OnlineConfig, OnlineRecalibration
from safepred.calibration.postprocess import PostProcessor
from safepred.errors import DataError
from safepred.inputs import (
    check_drive,
    check_frame,
    checked_actions,
    checked_windows,
    in_domain,
    scaled,
    window_reasons,
    window_stills,
)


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
        #: the monitor's own runtime policy, from the saved config (``configure``)
        config = self.postprocessor.alarm.config
        self.when_shifted, self.adapt_reset = config.when_shifted, config.adapt_reset
        #: the served alarm over a drive (``monitor.debounce``), reset with the window
        self.debounce = Debounce(config.debounce, config.clear_after)
        #: where the camera points (``monitor.mount``), followed over the deployment
        self.mount_mode = "off"
        self.tracker: MountTracker | None = None
        self._set_mount(config.mount)
        self._lost = False
        self._frames: deque = deque(maxlen=self.window)
        self._latents: deque = deque(maxlen=self.window)
        self._actions: deque = deque(maxlen=self.window)
        self._outside: deque = deque(maxlen=self.window)
        self._previous: np.ndarray | None = None  # the last frame, and how many in a row
        self._still = 0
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

    def _update_due(self) -> bool:
        """Whether the next ``_observe`` moves the statistics (its batch is then full)."""
        return False

    def _adaptation_state(self) -> Any:
        """The adapted statistics as they stand (``_load_adaptation``), to score a
        recorded drive as a deployment of its own and come back."""
        return None

    def _load_adaptation(self, state: Any) -> None:
        """The statistics ``_adaptation_state`` took."""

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

    def _set_mount(self, mode: str) -> None:
        mount = self.postprocessor.mount
        fitted = mount is not None and mount.fitted
        self.mount_mode = mode if fitted else "off"
        self.tracker = MountTracker(mount) if fitted and mode != "off" else None

    def mount_tracker(self) -> MountTracker | None:
        """A fresh deployment's view of the mount (None with ``monitor.mount: off`` or no
        fitted mount): what ``predict_episode`` carries from one drive to the next when
        the drives are one deployment."""
        return None if self.tracker is None else MountTracker(self.tracker.mount)

    def configure(self, when_shifted: str | None = None, adapt_reset: str | None = None,
                  adapt: str | None = None, adapt_momentum: float | None = None,
                  memo: str | None = None, mount: str | None = None) -> None:
        """Set this monitor's runtime policy (what a replay or a deployment chooses besides
        the fitted model; None keeps the saved setting): the shifted windows' alarm, when
        the adapted normalisation resets, the adaptation, MEMO and the camera mount's
        check. The saved config is never changed; the settings are checked as
        ``monitor.*`` keys are."""
        config = self.postprocessor.alarm.config
        changes = {k: v for k, v in {"when_shifted": when_shifted, "adapt_reset": adapt_reset,
                                     "adapt": adapt, "adapt_momentum": adapt_momentum,
                                     "memo": memo, "mount": mount}.items() if v is not None}
        chosen = dataclasses.replace(config, **changes)  # checked as a config is
        self.when_shifted, self.adapt_reset = chosen.when_shifted, chosen.adapt_reset
        if mount is not None:
            self._set_mount(chosen.mount)
        if adapt is not None or adapt_momentum is not None:
            self.set_adaptation(chosen.adapt, chosen.adapt_momentum)
        if memo is not None and not hasattr(self, "set_memo"):  # the ONNX runtime
            raise DataError(f"this monitor has no MEMO: memo {memo!r} needs a torch model")
        if memo is not None:
            self.set_memo(chosen.memo, chosen.memo_views, chosen.memo_lr)

    def enable_online(self, config: OnlineConfig | None = None) -> OnlineBounds:
        """Adapt the intervals (with ``recalibrate`` the chance, with ``alarm`` the alarm
        thresholds) to drift from the monitor's own delayed outcomes (see
        ``calibration.online``); returns the online intervals' state (reset, with the
        rest, by ``reset``)."""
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

    def _memo_windows(self, last: np.ndarray) -> np.ndarray:
        """Which windows (B,) MEMO adapts, given their last frames' latents (B, D)."""
        memo = np.zeros(len(last), bool)
        if self.memo_mode == "always":
            memo[:] = True
        elif self.memo_mode == "shifted" and self.shift is not None and self.shift.fitted:
            memo = self.shift.score(last) > self.shift.threshold
        return memo

    def _finish(self, raw: np.ndarray, latents: np.ndarray | None = None,
                why: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The post-processor's answer, with ``reason`` per window: why its alarm was
        forced (the domain's ``why`` per window), or "" where the model answered."""
        raw = np.asarray(raw, np.float64)
        if not np.isfinite(raw).all():
            raise DataError("the predictor returned NaN or inf; its weights are corrupt: "
                            "reload or retrain the model")
        outside = None if why is None else np.asarray(why, object) != ""
        out = self.postprocessor(raw, self.online, latents, outside, self.recalibration,
                                 self.online_alarm, self.when_shifted)
        out["reason"] = np.full(len(raw), "", dtype=object) if why is None else \
            np.asarray(why, object)
        return out

    def skip(self, reason: str, status: str = "missing") -> dict[str, np.ndarray]:
        """No frame to score this loop (a front end's missing or refused input): the
        window starts again, so no later answer spans the gap; an alarm (``closed``)."""
        self._clear_window()
        return self.closed(reason, status)

    def closed(self, reason: str, status: str = "error") -> dict[str, np.ndarray]:
        """The answer when the model cannot vouch for the robot (``status``: ``error``,
        ``warming_up``, or a front end's own): an alarm at every horizon, P(safe) unknown
        (nan), the vacuous interval [0, 1], never safe, and the ``reason``."""
        k = len(self.horizons)
        return {"p_safe": np.full(k, np.nan), "lower": np.zeros(k), "upper": np.ones(k),
                "safe": np.zeros(k, np.int64), "alarm": np.ones(k, bool),
                "raw": np.full(k, np.nan), "shifted": False,
                "out_of_domain": False, "adapted": False,
                "status": status, "reason": reason}

    @staticmethod
    def _adapted(out: dict[str, np.ndarray], memo: np.ndarray) -> dict[str, np.ndarray]:
        if memo.any():
            out["adapted"] = out.get("adapted", np.zeros(len(memo), bool)) | memo
        return out

    # ------------------------------------------------------------------ scoring

    def predict(self, images: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
        """Per-window results, each (B, K) over ``self.horizons``."""
        x = checked_windows(images, self.window, self.image_size)
        a = checked_actions(actions, (x.shape[0], self.window, self.action_dim))
        why, a = in_domain(self.postprocessor.domain, x.mean(2), a, still=window_stills(images))
        why = why.reshape(len(x), -1)
        outside = np.array([next((w for w in row[::-1] if w), "") for row in why], object)
        if not self.encoded:
            return self._finish(self._image_chances(x, a), why=outside)
        z = self._encode(x.reshape(-1, *x.shape[2:])).reshape(len(x), self.window, -1)
        memo = self._memo_windows(z[:, -1])
        out = self._finish(self._chances(z, a, memo), z[:, -1], outside)
        return self._adapted(out, memo)

    def predict_episode(self, images: np.ndarray, actions: np.ndarray, batch: int = 512,
                        mount: MountTracker | None = None) -> dict[str, np.ndarray]:
        """Results for every window of one drive, those ending at steps m-1..T-1, each
        (T-m+1, K). Each frame is encoded once (not once per window it appears in) and the
        head runs over windows of the cached latents. The camera mount's check
        (``monitor.mount``) follows the drive as ``step`` does, from a fresh deployment, or
        from ``mount`` (``mount_tracker``), which it carries on (drives of one
        deployment). A monitor that adapts its normalisation (``monitor.adapt``) adapts
        over the drive as ``step`` would from the fitted statistics (a recorded drive is a
        stream), encoding the frames between two moves of the statistics together; the
        live deployment's statistics are left as they were."""
        m = self.window
        frames = np.asarray(images)
        if frames.ndim != 4 or frames.shape[1:] != (self.image_size, self.image_size, 3):
            raise DataError(f"images must have shape (T, {self.image_size}, {self.image_size}, "
                            f"3), got {frames.shape}")
        a = checked_actions(actions, (len(frames), self.action_dim))
        if len(frames) < m:
            return {}
        still = still_runs(frames)
        # the domain judges the camera's frames, not the resampling that undoes a move
        scale = 255.0 if frames.dtype == np.uint8 else 1.0
        step_why, a = in_domain(self.postprocessor.domain, frames.mean(-1) / scale, a,
                                adapted=self._adapting and self.encoded, still=still)
        tracker = mount if mount is not None else self.mount_tracker()
        mount_why = None
        if tracker is not None:
            frames, mount_why, moves, moved = check_drive(tracker, self.mount_mode, frames)
        if mount_why is not None:
            step_why = np.where(step_why == "", mount_why, step_why)
        outside = window_reasons(step_why, m)
        aw = np.moveaxis(np.lib.stride_tricks.sliding_window_view(a, m, axis=0), -1, 1)
        parts = []
        if not self.encoded:
            win = np.moveaxis(np.lib.stride_tricks.sliding_window_view(frames, m, axis=0), -1, 1)
            for i in range(0, len(win), batch):
                parts.append(self._image_chances(checked_windows(win[i:i + batch], self.window,
                                                                   self.image_size),
                                                 np.ascontiguousarray(aw[i:i + batch])))
            out = self._finish(np.concatenate(parts), why=outside)
            if tracker is not None:
                out["mount"], out["mount_moved"] = moves[m - 1:], moved[m - 1:]
            return self._served(out)
        adapted = None
        if self._adapting:
            z, adapted = self._streamed(frames, step_why, still, batch)
        else:
            z = np.concatenate([self._encode(scaled(frames[i:i + batch]).transpose(0, 3, 1, 2))
                                for i in range(0, len(frames), batch)])
        zw = np.moveaxis(np.lib.stride_tricks.sliding_window_view(z, m, axis=0), -1, 1)
        memos = []
        for i in range(0, len(zw), batch):
            memo = self._memo_windows(zw[i:i + batch, -1])
            parts.append(self._chances(np.ascontiguousarray(zw[i:i + batch]),
                                       np.ascontiguousarray(aw[i:i + batch]), memo))
            memos.append(memo)
        out = self._finish(np.concatenate(parts), z[m - 1:], outside)
        if tracker is not None:
            out["mount"], out["mount_moved"] = moves[m - 1:], moved[m - 1:]
        if adapted is not None:
            out["adapted"] = adapted[m - 1:]
        return self._served(self._adapted(out, np.concatenate(memos)))

    def _streamed(self, frames: np.ndarray, why: np.ndarray, still: np.ndarray, batch: int
                  ) -> tuple[np.ndarray, np.ndarray]:
        """The latents (T, D) of a drive's frames with the normalisation adapting over it
        as ``step`` adapts it, from the fitted statistics, and per frame whether they had
        moved; the statistics are put back as they were."""
        x = scaled(frames).transpose(0, 3, 1, 2)
        parts: list[np.ndarray] = []
        adapted = np.zeros(len(x), bool)
        saved = self._adaptation_state()
        self._reset_adaptation()
        lost, start = False, 0

        def flush(end: int) -> None:
            for i in range(start, end, batch):
                parts.append(self._encode(x[i:min(end, i + batch)]))

        try:
            for t in range(len(x)):
                if (self.adapt == "always" or lost) and not why[t] and still[t] == 1:
                    if self._update_due():  # the frames so far saw the statistics as they were
                        flush(t)
                        start = t
                    self._observe(x[t])
                adapted[t] = self._adapted_frames() > 0
                if self.adapt == "shifted":  # whether the next frame adapts needs this one's
                    flush(t + 1)
                    start = t + 1
                    if t >= self.window - 1 and self.shift is not None and self.shift.fitted:
                        lost = bool(self.shift.score(parts[-1][-1:])[0] > self.shift.threshold)
            flush(len(x))
        finally:
            self._load_adaptation(saved)
        return np.concatenate(parts), adapted

    def _served(self, out: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """A whole drive's windows' alarms as served over it (``monitor.debounce``); a
        window outside the valid domain stays an alarm."""
        if self.debounce.active and len(out["alarm"]):
            forced = np.asarray(out.get("out_of_domain", False), bool).reshape(-1, 1)
            out["alarm"] = self.debounce.sequence(out["alarm"]) | forced
        return out

    # ------------------------------------------------------------------ the loop

    def new_episode(self) -> None:
        """Start a new episode of the same deployment: clears the rolling window and the
        predictions still waiting for their outcome (their episode ended; use
        ``end_episode`` to resolve them). What the deployment learnt stays: the online
        intervals, and the adapted normalisation statistics unless ``monitor.adapt_reset``
        is ``episode`` (then they return to the fitted ones). ``reset`` restores all."""
        if self.adapt_reset == "episode":
            self._reset_adaptation()
            self._lost = False
        if self.tracker is not None:  # the ended drive's last frames never join its mean
            self.tracker.end_drive()
        self._clear_window()
        for pending in self._pending:
            pending.clear()
        self._last_unsafe = self._t - 1

    def _clear_window(self) -> None:
        self._frames.clear()
        self._latents.clear()
        self._actions.clear()
        self._outside.clear()
        self._previous, self._still = None, 0
        self.debounce.reset()

    def reset(self) -> None:
        """Back to the fitted model: a new episode, the fitted normalisation statistics
        (every adaptation undone) and the online intervals, recalibration and alarm
        thresholds as fitted."""
        self.new_episode()
        if self.online is not None:
            self.online.reset()
        if self.recalibration is not None:
            self.recalibration.reset()
        if self.online_alarm is not None:
            self.online_alarm.reset()
        self._reset_adaptation()
        self._lost = False
        if self.tracker is not None:
            self.tracker.reset()

    #: the former name of ``reset`` (a new deployment)
    reset_deployment = reset

    def end_episode(self, failure: bool) -> None:
        """The episode ended: after a failure every waiting prediction's outcome is unsafe
        (a failure is absorbing); after a time limit they are unknown and dropped."""
        if failure:
            for j, pending in enumerate(self._pending):
                for _, g, p, passed in pending:
                    self._learn(j, g, p, passed, 0.0)
        self.new_episode()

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
             ) -> dict[str, np.ndarray]:
        """Push one frame and action; returns results (K,) with ``status`` ``scored``
        once the window is full, and before that (``warming_up``) or after an internal
        error (``error``) an alarm with its ``reason`` (``closed``).

        ``safe``: whether the robot is safe at this step, when it knows; the predictions
        made k steps ago are then resolved (what the online intervals learn from).

        Raises:
            DataError: a frame or action that is not one (shape, dtype, NaN): refused.
        """
        try:
            f = np.asarray(frame)
            want = (self.image_size, self.image_size, 3)
            if f.shape != want:
                raise DataError(f"frame must have shape {want}, got {f.shape}; resize frames "
                                f"to {self.image_size}x{self.image_size}")
            x = scaled(f[None]).transpose(0, 3, 1, 2)
            a = checked_actions(np.reshape(action, -1), (self.action_dim,))
        except (DataError, TypeError, ValueError) as exc:
            # refused: the window starts again, so no later answer spans the gap
            self._clear_window()
            if isinstance(exc, DataError):
                raise
            raise DataError(f"frame or action is not an array of numbers: "
                            f"{str(exc).splitlines()[0][:160]}") from None
        self._t += 1
        try:
            if safe is not None:
                self._resolve(bool(safe))
            return self._step(f, x, a)
        except Exception as exc:  # fail closed: the window starts again from clean frames
            self._clear_window()
            line = str(exc).splitlines()[0][:200] if str(exc) else ""
            return self.closed(f"error: {type(exc).__name__}: {line}")

    def _step(self, f: np.ndarray, x: np.ndarray, a: np.ndarray) -> dict[str, np.ndarray]:
        self._still = int(still_runs(f[None], self._still, self._previous)[0])
        self._previous = f.copy()
        # the domain judges the camera's frame, not the resampling that undoes a move
        why, a = in_domain(self.postprocessor.domain, x.mean(1), a[None], adapted=self._adapting,
                                 still=np.array([self._still]))
        mount_why = ""
        if self.tracker is not None:
            undone, mount_why = check_frame(self.tracker, self.mount_mode, x[0])
            x = undone[None]
        self._outside.append(str(why[0]) or mount_why)
        self._actions.append(a[0])
        z = None
        if self.encoded:
            # only a frame inside the domain may move the statistics (a black frame, a
            # covered lens must not teach the encoder what the road looks like)
            # nor a frame repeated (a camera freezing teaches nothing new), nor one whose
            # moved camera is not undone
            if self._adapting and (self.adapt == "always" or self._lost) and not why[0] \
                    and not mount_why and self._still == 1:
                self._observe(x[0])
            z = self._encode(x)
            self._latents.append(z[0])
        else:
            self._frames.append(x[0])
        if len(self._actions) < self.window:
            return self.closed(f"warming up: {len(self._actions)} of {self.window} frames",
                               "warming_up")
        a = np.stack(tuple(self._actions))[None]
        memo = False
        if self.encoded:  # as in predict: MEMO where the window's own last frame says so
            memo = bool(self._memo_windows(z)[0])
            raw = self._chances(np.stack(tuple(self._latents))[None], a, np.array([memo]))
        else:
            raw = self._image_chances(np.stack(tuple(self._frames))[None], a)
        reason = next((w for w in reversed(self._outside) if w), "")
        out = self._finish(raw, z, np.array([reason], object))
        if self.debounce.active:  # the alarm as served over the drive; outside: at once
            out["alarm"] = self.debounce(out["alarm"][0])[None] | bool(reason)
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
        answer = {k: v[0] for k, v in out.items()}
        if self.tracker is not None:
            answer["mount"], answer["mount_moved"] = self.tracker.move.copy(), self.tracker.moved
        answer["status"] = "scored"
        return answer
