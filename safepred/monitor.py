"""``SafetyMonitor``: the fitted pipeline in the robot's loop, and its MLflow pyfunc model.

The monitor holds the predictor, one calibrator and one conformal bound table per horizon.
``predict`` takes windows of uint8 frames (B, m, H, W, 3) and actions (B, m, A) and
returns per horizon p_safe (calibrated), lower, upper and the safe/unsafe label. ``step``
runs online, frame by frame, keeping a rolling window; predictors with an encoder cache
each frame's latent so a frame is encoded once, not m times.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch

from safepred.errors import DataError


class SafetyMonitor:
    """Calibrated, bounded safety chances from image windows."""

    def __init__(self, predictor: torch.nn.Module, horizons: list[int], window: int,
                 image_size: int, action_dim: int, calibrators: list | None = None,
                 bounds: list | None = None, threshold: float = 0.5,
                 info: dict[str, Any] | None = None) -> None:
        self.predictor = predictor.eval()
        self.horizons, self.window = list(horizons), window
        self.image_size, self.action_dim = image_size, action_dim
        self.calibrators, self.bounds = calibrators, bounds
        self.threshold, self.info = threshold, dict(info or {})
        self._frames: deque = deque(maxlen=window)
        self._latents: deque = deque(maxlen=window)
        self._actions: deque = deque(maxlen=window)

    def _images(self, images: np.ndarray) -> torch.Tensor:
        """Validated frames (B, m, 3, H, W) in [0, 1]: uint8 0..255, or float in [0, 1]."""
        x = np.asarray(images)
        want = (self.window, self.image_size, self.image_size, 3)
        if x.ndim != 5 or x.shape[1:] != want:
            raise DataError(f"images must have shape (B, {', '.join(map(str, want))}), got "
                            f"{x.shape}; resize frames to {self.image_size}x{self.image_size}")
        return self._scaled(x).permute(0, 1, 4, 2, 3)

    @staticmethod
    def _scaled(x: np.ndarray) -> torch.Tensor:
        if x.dtype == np.uint8:
            return torch.from_numpy(np.ascontiguousarray(x)).float().div_(255.0)
        if not np.issubdtype(x.dtype, np.floating):
            raise DataError(f"images must be uint8 (0..255) or float in [0, 1], got dtype "
                            f"{x.dtype}; convert with images.astype(np.uint8)")
        if not np.isfinite(x).all():
            raise DataError("images contain NaN or inf")
        if x.size and (x.min() < 0.0 or x.max() > 1.0):
            raise DataError(f"float images must lie in [0, 1], got values in [{x.min():.3g}, "
                            f"{x.max():.3g}]; pass uint8 frames or divide by 255")
        return torch.from_numpy(np.ascontiguousarray(x, np.float32))

    def _actions_tensor(self, actions: np.ndarray, shape: tuple[int, ...]) -> torch.Tensor:
        """Validated finite float32 actions of ``shape`` (a copy: inputs may be read-only)."""
        try:
            a = np.array(actions, np.float32)
        except (TypeError, ValueError) as exc:
            raise DataError(f"actions must be numbers, got {actions!r:.80}") from exc
        if a.shape != shape:
            want = ", ".join(["B", *map(str, shape[1:])] if len(shape) == 3 else map(str, shape))
            raise DataError(f"actions must have shape ({want}), got {a.shape}")
        if not np.isfinite(a).all():
            raise DataError("actions contain NaN or inf; a monitor never scores a window "
                            "whose actions are unknown")
        return torch.from_numpy(a)

    def _finish(self, raw: np.ndarray) -> dict[str, np.ndarray]:
        if not np.isfinite(raw).all():
            raise DataError("the predictor returned NaN or inf for a finite input; its "
                            "weights are corrupt: reload or retrain the model")
        p = raw.copy()
        lower, upper = p.copy(), p.copy()
        for j in range(p.shape[1]):
            if self.calibrators:
                p[:, j] = self.calibrators[j](raw[:, j])
            if self.bounds:
                lower[:, j], upper[:, j] = self.bounds[j].interval(p[:, j])
            else:
                lower[:, j], upper[:, j] = p[:, j], p[:, j]
        return {"p_safe": p, "lower": lower, "upper": upper,
                "safe": (p > self.threshold).astype(np.int64), "raw": raw}

    @torch.no_grad()
    def predict(self, images: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
        """Per-window results, each (B, K) over ``self.horizons``."""
        x = self._images(images)
        a = self._actions_tensor(actions, (x.shape[0], self.window, self.action_dim))
        raw = torch.sigmoid(self.predictor(x, a)).numpy().astype(np.float64)
        return self._finish(raw)

    def reset(self) -> None:
        """Start a new episode (clears the rolling window)."""
        self._frames.clear()
        self._latents.clear()
        self._actions.clear()

    @torch.no_grad()
    def step(self, frame: np.ndarray, action: np.ndarray) -> dict[str, np.ndarray] | None:
        """Push one frame and action; returns results (K,) once the window is full."""
        f = np.asarray(frame)
        want = (self.image_size, self.image_size, 3)
        if f.shape != want:
            raise DataError(f"frame must have shape {want}, got {f.shape}; resize frames to "
                            f"{self.image_size}x{self.image_size}")
        x = self._scaled(f[None]).permute(0, 3, 1, 2)
        a = self._actions_tensor(np.reshape(action, -1), (self.action_dim,))
        self._actions.append(a.numpy())
        encoder = getattr(self.predictor, "encoder", None)
        if encoder is not None:
            self._latents.append(encoder.encode(x)[0])
        else:
            self._frames.append(x[0])
        if len(self._actions) < self.window:
            return None
        a = torch.as_tensor(np.stack(self._actions))[None]
        if encoder is not None:
            logits = self.predictor.forward_latents(torch.stack(list(self._latents))[None], a)
        else:
            logits = self.predictor(torch.stack(list(self._frames))[None], a)
        out = self._finish(torch.sigmoid(logits).numpy().astype(np.float64))
        return {k: v[0] for k, v in out.items()}

    def save(self, path: str | Path) -> Path:
        """Write the whole monitor to one file (atomically)."""
        path = Path(path)
        tmp = path.with_name(f".tmp-{path.name}")
        state = {k: v for k, v in self.__dict__.items() if not k.startswith("_")}
        torch.save(state, tmp)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> SafetyMonitor:
        state = torch.load(path, map_location="cpu", weights_only=False)
        return cls(**state)


def load(uri: str) -> SafetyMonitor:
    """A registered or logged model (``models:/safepred-donkey@champion``, ``runs:/...``) or
    a saved monitor file, as a ``SafetyMonitor``."""
    if Path(uri).is_file():
        return SafetyMonitor.load(uri)
    import mlflow.pyfunc

    from safepred.tracking import tracking_uri

    mlflow.set_tracking_uri(tracking_uri())
    return mlflow.pyfunc.load_model(uri).unwrap_python_model().monitor


try:
    import mlflow.pyfunc as _pyfunc

    class SafepredModel(_pyfunc.PythonModel):
        """pyfunc wrapper: ``predict({"images": ..., "actions": ...})`` -> one row per
        (window, horizon) with p_safe, lower, upper and label."""

        def load_context(self, context) -> None:
            self.monitor = SafetyMonitor.load(context.artifacts["monitor"])

        def predict(self, context, model_input, params=None):
            import pandas as pd

            if hasattr(model_input, "to_dict") and not isinstance(model_input, dict):
                raise DataError("pass a dict {'images': array, 'actions': array}")
            out = self.monitor.predict(model_input["images"], model_input["actions"])
            rows = []
            for i in range(out["p_safe"].shape[0]):
                for j, k in enumerate(self.monitor.horizons):
                    rows.append({"window": i, "horizon": k, "p_safe": out["p_safe"][i, j],
                                 "lower": out["lower"][i, j], "upper": out["upper"][i, j],
                                 "label": "safe" if out["safe"][i, j] else "unsafe"})
            return pd.DataFrame(rows)
except ImportError:  # pragma: no cover - mlflow is a dependency
    SafepredModel = None
