"""``SafetyMonitor``: the fitted pipeline in the robot's loop (torch and numpy only; the
MLflow pyfunc wrapper is ``safepred.pyfunc_model``).

The monitor holds the predictor and its fitted ``PostProcessor`` (a calibrator and a
conformal bound table per horizon, the alarm thresholds and, for predictors with an
encoder, a per-frame shift score). ``predict`` takes windows of uint8 frames
(B, m, H, W, 3) and actions (B, m, A) and returns per horizon p_safe (calibrated), lower,
upper, the safe/unsafe label and ``alarm``: the post-processor's answer. ``step`` runs
online, frame by frame: each frame is encoded once (its latent is kept in a rolling
window) and only the head runs over the window. Given the robot's own safety at each step
(``step(..., safe=...)``), the monitor resolves its predictions k steps later and, with
``enable_online``, adapts its intervals (and with ``recalibrate`` its chances) to drift
(``calibration.online``) for the whole deployment. With ``monitor.adapt`` (or
``set_adaptation``) ``step`` also re-estimates the encoder's normalisation statistics from
the frames it sees (``adaptation.norm``); ``predict`` and ``predict_episode`` score with the
statistics as they stand. With ``monitor.memo`` (or ``set_memo``) every scoring path adapts
the head to each window by MEMO before scoring it (``adaptation.memo.WindowMEMO``, the
weights restored after every window, so it stays stateless); ``adapted`` says where.
``reset_deployment`` undoes every adaptation.
"""

from __future__ import annotations

import json
from collections import deque
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch

from safepred.adaptation.memo import WindowMEMO
from safepred.adaptation.norm import NormAdaptation
from safepred.atomic import atomic_path
from safepred.calibration.online import OnlineBounds, OnlineConfig, OnlineRecalibration
from safepred.calibration.postprocess import PostProcessor
from safepred.errors import DataError


class SafetyMonitor:
    """Calibrated, bounded safety chances from image windows.

    Args:
        predictor: the trained window -> logits model (``models.predictors``).
        horizons, window, image_size, action_dim: what its inputs and outputs are.
        postprocessor: the fitted ``PostProcessor`` (None: raw scores, no bounds, alarms
            at P(safe) <= 0.5).
        info: what the model is (system, label mode, ...), saved with it.
    """

    def __init__(self, predictor: torch.nn.Module, horizons: list[int], window: int,
                 image_size: int, action_dim: int, postprocessor: PostProcessor | None = None,
                 info: dict[str, Any] | None = None) -> None:
        self.predictor = predictor.eval()
        self.horizons, self.window = list(horizons), window
        self.image_size, self.action_dim = image_size, action_dim
        self.postprocessor = postprocessor or PostProcessor()
        self.info = dict(info or {})
        self.label = self.info.get("label", "at")
        self.encoder = predictor.encoder
        self.online: OnlineBounds | None = None
        self.recalibration: OnlineRecalibration | None = None
        self.norm: NormAdaptation | None = None
        self.memo: WindowMEMO | None = None
        self.memo_mode = "off"
        self._lost = False
        config = self.postprocessor.alarm.config
        self.set_adaptation(config.adapt, config.adapt_momentum)
        self.set_memo(config.memo, config.memo_views, config.memo_lr)
        self._frames: deque = deque(maxlen=window)
        self._latents: deque = deque(maxlen=window)
        self._actions: deque = deque(maxlen=window)
        self._outside: deque = deque(maxlen=window)
        self._t = 0
        self._last_unsafe = -1
        self._pending: list[deque] = [deque() for _ in self.horizons]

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
        """Adapt the intervals (and with ``recalibrate`` the chance) to drift from the
        monitor's own delayed outcomes (see ``calibration.online``); returns the online
        intervals' state (reset, with the recalibration, by ``reset_deployment``)."""
        if not self.bounds:
            raise DataError("online intervals need the fitted conformal bounds")
        config = config or OnlineConfig(enabled=True)
        self.online = OnlineBounds(self.bounds, config=config)
        self.recalibration = OnlineRecalibration(len(self.horizons), config) \
            if config.recalibrate else None
        return self.online

    def set_adaptation(self, mode: str, momentum: float = 0.1) -> None:
        """Adapt the encoder's normalisation statistics in ``step``: ``off``, ``always`` or
        ``shifted`` (while the shift score flags the frames; ``monitor.adapt``). A
        predictor without an encoder, or one without batch norm, has nothing to adapt."""
        from safepred.calibration.postprocess import ADAPT

        if mode not in ADAPT:
            raise DataError(f"adaptation must be one of {list(ADAPT)}, got {mode!r}")
        if self.norm is not None:
            self.norm.restore()
        self.adapt, self.norm, self._lost = mode, None, False
        if mode != "off" and self.encoder is not None:
            try:
                self.norm = NormAdaptation(self.encoder, momentum)
            except ValueError:
                self.adapt = "off"

    def set_memo(self, mode: str, views: int = 8, lr: float = 5e-3) -> None:
        """Adapt the head to each window by MEMO before scoring it (``step``, ``predict``,
        ``predict_episode``): ``off``, ``always`` or ``shifted`` (``monitor.memo``). A
        predictor without an encoder has no latent window to augment (MEMO of an image
        evaluator is ``safepred.uda``'s offline report)."""
        from safepred.calibration.postprocess import ADAPT

        if mode not in ADAPT:
            raise DataError(f"MEMO must be one of {list(ADAPT)}, got {mode!r}")
        self.memo, self.memo_mode = None, "off"
        if mode == "off" or self.encoder is None:
            return
        shift = self.postprocessor.shift
        scale = None
        if shift is not None and shift.fitted:  # the spread of the cal frames' latents
            cov = np.linalg.inv(shift.precision)
            scale = torch.from_numpy(np.sqrt(np.clip(np.diag(cov), 1e-12, None))).float()
        self.memo = WindowMEMO(self.predictor, views, lr, scale=scale)
        self.memo_mode = mode

    def _images(self, images: np.ndarray) -> torch.Tensor:
        """Validated frames (B, m, 3, H, W) in [0, 1]: uint8 0..255, or float in [0, 1]."""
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
        return self._scaled(x).permute(0, 1, 4, 2, 3)

    @staticmethod
    def _scaled(x: np.ndarray) -> torch.Tensor:
        if x.dtype == np.uint8:
            x = np.ascontiguousarray(x) if x.flags.writeable else np.array(x)  # memmaps
            return torch.from_numpy(x).float().div_(255.0)
        if not np.issubdtype(x.dtype, np.floating):
            raise DataError(f"images must be uint8 (0..255) or float in [0, 1], got dtype "
                            f"{x.dtype}; convert with images.astype(np.uint8)")
        if not np.isfinite(x).all():
            raise DataError("images contain NaN or inf")
        if x.size and (x.min() < 0.0 or x.max() > 1.0):
            raise DataError(f"float images must lie in [0, 1], got values in [{x.min():.3g}, "
                            f"{x.max():.3g}]; pass uint8 frames or divide by 255")
        return torch.from_numpy(np.array(x, np.float32))

    def _actions_tensor(self, actions: np.ndarray, shape: tuple[int, ...]) -> torch.Tensor:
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
        return torch.from_numpy(a)

    def _in_domain(self, intensities: torch.Tensor, actions: torch.Tensor,
                   adapted: bool = False) -> tuple[np.ndarray, torch.Tensor]:
        """Per step (n,), whether its frame (mean intensity) or action lies outside the
        model's valid input domain, and the actions clipped into it; ``adapted``: the
        frame is encoded with normalisation adapted to the stream (``step`` only), which
        accepts a wider range of exposure."""
        domain = self.postprocessor.domain
        if domain is None or not domain.fitted:
            return np.zeros(len(actions), bool), actions
        flat = actions.reshape(-1, actions.shape[-1]).numpy()
        outside = domain.outside(intensities.reshape(-1).numpy(), flat, adapted)
        clipped = torch.from_numpy(domain.clip(flat)).reshape(actions.shape)
        return outside, clipped

    def _finish(self, raw: np.ndarray, latents: torch.Tensor | None = None,
                outside: np.ndarray | None = None) -> dict[str, np.ndarray]:
        if not np.isfinite(raw).all():
            raise DataError("the predictor returned NaN or inf for an input inside its "
                            "domain; its weights are corrupt: reload or retrain the model")
        return self.postprocessor(raw, self.online,
                                  None if latents is None else latents.numpy(), outside,
                                  self.recalibration)

    @torch.no_grad()
    def predict(self, images: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
        """Per-window results, each (B, K) over ``self.horizons``."""
        x = self._images(images)
        a = self._actions_tensor(actions, (x.shape[0], self.window, self.action_dim))
        outside, a = self._in_domain(x.mean((2, 3, 4)), a)
        outside = outside.reshape(len(x), -1).any(1)
        if self.encoder is None:
            raw = torch.sigmoid(self.predictor(x, a)).numpy().astype(np.float64)
            return self._finish(raw, outside=outside)
        z = self.predictor.encode(x)  # (B, m, D): the last frame's latent gives the shift score
        logits, memo = self._head(z, a)
        out = self._finish(torch.sigmoid(logits).numpy().astype(np.float64), z[:, -1], outside)
        return self._adapted(out, memo)

    def _head(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, np.ndarray]:
        """The head's logits (B, K) over windows of latents (B, m, D), each window through
        MEMO where ``monitor.memo`` says so (all, or those whose last frame the shift score
        flags), and which windows it adapted (B,)."""
        logits = self.predictor.forward_latents(z, a)
        memo = np.zeros(len(z), bool)
        if self.memo is None:
            return logits, memo
        if self.memo_mode == "always":
            memo[:] = True
        elif self.shift is not None and self.shift.fitted:
            memo = self.shift.score(z[:, -1].numpy()) > self.shift.threshold
        for i in np.flatnonzero(memo):  # MEMO adapts per window: one at a time
            logits[i:i + 1] = self.memo.logits(z[i:i + 1], a[i:i + 1])
        return logits, memo

    @staticmethod
    def _adapted(out: dict[str, np.ndarray], memo: np.ndarray) -> dict[str, np.ndarray]:
        if memo.any():
            out["adapted"] = out.get("adapted", np.zeros(len(memo), bool)) | memo
        return out

    @torch.no_grad()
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
        a = self._actions_tensor(actions, (len(frames), self.action_dim))
        if len(frames) < m:
            return {}
        scale = 255.0 if frames.dtype == np.uint8 else 1.0
        intensity = torch.from_numpy(frames.reshape(len(frames), -1).mean(1) / scale)
        step_outside, a = self._in_domain(intensity, a)
        outside = np.lib.stride_tricks.sliding_window_view(step_outside, m).any(1)
        encoder = self.predictor.encoder
        aw = a.unfold(0, m, 1).movedim(-1, 1)  # (N, m, A)
        parts = []
        if encoder is None:
            win = np.lib.stride_tricks.sliding_window_view(frames, m, axis=0)
            win = np.moveaxis(win, -1, 1)  # (N, m, H, W, 3)
            for i in range(0, len(win), batch):
                x = self._images(win[i:i + batch])
                parts.append(torch.sigmoid(self.predictor(x, aw[i:i + batch])))
        else:
            z = torch.cat([encoder.encode(self._scaled(frames[i:i + batch]).permute(0, 3, 1, 2))
                           for i in range(0, len(frames), batch)])
            zw = z.unfold(0, m, 1).movedim(-1, 1)  # (N, m, D)
            memos = []
            for i in range(0, len(zw), batch):
                logits, memo = self._head(zw[i:i + batch], aw[i:i + batch])
                parts.append(torch.sigmoid(logits))
                memos.append(memo)
            out = self._finish(torch.cat(parts).numpy().astype(np.float64), z[m - 1:],
                               outside)
            return self._adapted(out, np.concatenate(memos))
        return self._finish(torch.cat(parts).numpy().astype(np.float64), outside=outside)

    def reset(self) -> None:
        """Start a new episode: clears the rolling window and the predictions still waiting
        for their outcome (their episode ended; use ``end_episode`` to resolve them). The
        online intervals keep adapting across episodes (``reset_deployment`` resets them)."""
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
        if self.norm is not None:
            self.norm.reset()
        self._lost = False

    def end_episode(self, failure: bool) -> None:
        """The episode ended: after a failure every waiting prediction's outcome is unsafe
        (a failure is absorbing); after a time limit they are unknown and dropped."""
        if failure:
            for j, pending in enumerate(self._pending):
                for _, g, p in pending:
                    self._learn(j, g, p, 0.0)
        self.reset()

    def _learn(self, j: int, g: float, p: float, outcome: float) -> None:
        """One resolved prediction: served chance ``g``, fitted chance ``p``."""
        if self.online is not None:
            self.online.update(j, g, outcome)
        if self.recalibration is not None:
            self.recalibration.update(j, p, outcome)

    def _resolve(self, safe: bool) -> None:
        """Record this step's safety and resolve the predictions whose horizon it ends."""
        if not safe:
            self._last_unsafe = self._t
        for j, k in enumerate(self.horizons):
            pending = self._pending[j]
            while pending and pending[0][0] + k <= self._t:
                i, g, p = pending.popleft()
                if self.label == "through":
                    outcome = float(self._last_unsafe < i)  # safe over [i, i + k]
                else:
                    outcome = float(safe)
                self._learn(j, g, p, outcome)

    @torch.no_grad()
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
        x = self._scaled(f[None]).permute(0, 3, 1, 2)
        a = self._actions_tensor(np.reshape(action, -1), (self.action_dim,))
        self._t += 1
        if safe is not None:
            self._resolve(bool(safe))
        outside, a = self._in_domain(x.mean((1, 2, 3)), a[None], adapted=self.norm is not None)
        self._outside.append(bool(outside[0]))
        self._actions.append(a[0])
        z = None
        if self.encoder is not None:
            if self.norm is not None and (self.adapt == "always" or self._lost):
                self.norm.push(x[0])
            z = self.encoder.encode(x)
            self._latents.append(z[0])
        else:
            self._frames.append(x[0])
        if len(self._actions) < self.window:
            return None
        a = torch.stack(tuple(self._actions))[None]
        memo = self.memo is not None and (self.memo_mode == "always" or self._lost)
        if self.encoder is not None:
            z_window = torch.stack(tuple(self._latents))[None]
            logits = self.memo.logits(z_window, a) if memo else \
                self.predictor.forward_latents(z_window, a)
        else:
            logits = self.predictor(torch.stack(tuple(self._frames))[None], a)
        out = self._finish(torch.sigmoid(logits).numpy().astype(np.float64), z,
                           np.array([any(self._outside)]))
        if self.norm is not None or self.memo is not None:
            self._lost = bool(out.get("shifted", np.zeros(1, bool))[0])
            moved = memo or (self.norm is not None and self.norm.frames > 0)
            out["adapted"] = out.get("adapted", np.zeros(1, bool)) | moved
        fitted = out.get("p_fitted", out["p_safe"])
        for j, pending in enumerate(self._pending):
            pending.append((self._t, float(out["p_safe"][0, j]), float(fitted[0, j])))
        return {k: v[0] for k, v in out.items()}

    def save(self, path: str | Path) -> Path:
        """Write the monitor to one file (atomically) that loads without running code:
        the predictor as a JSON spec plus its ``state_dict``, the post-processor as plain
        arrays (``torch.load(weights_only=True)`` reads it)."""
        from safepred.models.spec import spec_of

        path = Path(path)
        state = {
            "format": FORMAT,
            "predictor": json.dumps(spec_of(self.predictor)),
            "weights": self.predictor.state_dict(),
            "horizons": list(self.horizons), "window": int(self.window),
            "image_size": int(self.image_size), "action_dim": int(self.action_dim),
            "info": json.dumps(self.info, default=str),
            "postprocessor": _tensors(self.postprocessor.state()),
        }
        with atomic_path(path) as tmp, (self.norm.fitted() if self.norm else nullcontext()):
            state["weights"] = self.predictor.state_dict()  # never the adapted statistics
            torch.save(state, tmp)
        return path

    @classmethod
    def load(cls, path: str | Path) -> SafetyMonitor:
        """Read a file written by ``save``; nothing in it is unpickled as code.

        Raises:
            DataError: not a monitor file (or one written by an older version).
        """
        from safepred.models.spec import build

        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises UnpicklingError for anything but data
            raise DataError(f"{path} is not a safepred monitor file that loads safely "
                            f"(weights only): {str(exc).splitlines()[0][:200]}; refit, or "
                            "save it again with this version") from None
        if not isinstance(state, dict) or state.get("format") != FORMAT:
            found = state.get("format") if isinstance(state, dict) else None
            raise DataError(f"{path} is not a {FORMAT} file (found {found}); refit the model "
                            "with this version of safepred")
        predictor = build(json.loads(state["predictor"]))
        predictor.load_state_dict(state["weights"])
        return cls(predictor, state["horizons"], state["window"], state["image_size"],
                   state["action_dim"], PostProcessor.from_state(_arrays(state["postprocessor"])),
                   json.loads(state["info"]))


#: the monitor file format (spec + weights + the post-processor's arrays; version 2 kept
#: its calibrators, bounds and alarms as separate entries, version 1 pickled objects)
FORMAT = "safepred-monitor/3"


def _tensors(value):
    """``value`` with every numpy array inside it as a tensor (weights-only files)."""
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value))
    if isinstance(value, dict):
        return {k: _tensors(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_tensors(v) for v in value]
    return value


def _arrays(value):
    """The inverse of ``_tensors``."""
    if isinstance(value, torch.Tensor):
        return value.numpy()
    if isinstance(value, dict):
        return {k: _arrays(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_arrays(v) for v in value]
    return value
