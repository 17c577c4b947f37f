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
``reset`` undoes every adaptation (``new_episode`` keeps it for the deployment).
"""

from __future__ import annotations

import hashlib
import json
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch

from safepred.adaptation.memo import WindowMEMO
from safepred.adaptation.norm import NormAdaptation
from safepred.atomic import atomic_path
from safepred.calibration.alarm import ADAPT
from safepred.calibration.postprocess import PostProcessor
from safepred.errors import DataError
from safepred.loop import MonitorLoop
from safepred.models.spec import build, spec_of


class SafetyMonitor(MonitorLoop):
    """Calibrated, bounded safety chances from image windows, with torch running the
    networks (the loop itself is ``MonitorLoop``'s).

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
        super().__init__(horizons, window, image_size, action_dim, postprocessor, info,
                         encoded=predictor.encoder is not None)
        self.predictor = predictor.eval()
        self.encoder = predictor.encoder
        self.norm: NormAdaptation | None = None
        self.memo: WindowMEMO | None = None
        config = self.postprocessor.alarm.config
        self.set_adaptation(config.adapt, config.adapt_momentum)
        self.set_memo(config.memo, config.memo_views, config.memo_lr)

    def set_adaptation(self, mode: str, momentum: float = 0.1) -> None:
        """Adapt the encoder's normalisation statistics in ``step``: ``off``, ``always`` or
        ``shifted`` (while the shift score flags the frames; ``monitor.adapt``). A
        predictor without an encoder, or one without batch norm, has nothing to adapt."""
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

    # ------------------------------------------------------------------ the torch backend

    @torch.no_grad()
    def _encode(self, frames: np.ndarray) -> np.ndarray:
        return self.encoder.encode(torch.from_numpy(frames)).numpy()

    @torch.no_grad()
    def _chances(self, latents: np.ndarray, actions: np.ndarray, memo: np.ndarray
                 ) -> np.ndarray:
        z, a = torch.from_numpy(latents), torch.from_numpy(actions)
        logits = self.predictor.forward_latents(z, a)
        if self.memo is not None:
            for i in np.flatnonzero(memo):  # MEMO adapts per window: one at a time
                logits[i:i + 1] = self.memo.logits(z[i:i + 1], a[i:i + 1])
        return torch.sigmoid(logits).numpy()

    @torch.no_grad()
    def _image_chances(self, images: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return torch.sigmoid(self.predictor(torch.from_numpy(images),
                                            torch.from_numpy(actions))).numpy()

    @property
    def _adapting(self) -> bool:
        return self.norm is not None

    def _observe(self, frame: np.ndarray) -> None:
        self.norm.push(torch.from_numpy(np.ascontiguousarray(frame)))

    def _adapted_frames(self) -> int:
        return self.norm.frames if self.norm is not None else 0

    def _update_due(self) -> bool:
        return self.norm is not None and len(self.norm._buffer) + 1 >= self.norm.batch

    def _adaptation_state(self):
        if self.norm is None:
            return None
        return self.norm._statistics(), self.norm.frames, list(self.norm._buffer)

    def _load_adaptation(self, state) -> None:
        if self.norm is not None and state is not None:
            statistics, self.norm.frames, self.norm._buffer = state
            self.norm._load(statistics)

    def _reset_adaptation(self) -> None:
        if self.norm is not None:
            self.norm.reset()

    def save(self, path: str | Path) -> Path:
        """Write the monitor to one file (atomically) that loads without running code:
        the predictor as a JSON spec plus its ``state_dict``, the post-processor as plain
        arrays (``torch.load(weights_only=True)`` reads it)."""
        path = Path(path)
        state: dict[str, Any] = {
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
            state["digest"] = digest(state)
            torch.save(state, tmp)
        return path

    @classmethod
    def load(cls, path: str | Path, verify: bool = True) -> SafetyMonitor:
        """Read a file written by ``save``; nothing in it is unpickled as code, and its
        contents (weights, settings, post-processor) must match the digest saved with
        them (``verify`` False admits a file saved before digests, and only that).

        Raises:
            DataError: not a monitor file (or one written by an older version), or one
                whose contents differ from its digest.
        """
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
        if "digest" not in state:
            if verify:
                raise DataError(f"{path} carries no digest of its contents (saved before "
                                "safepred checked them), so a damaged or edited file cannot "
                                "be told from a sound one; refit, or load it with "
                                "SafetyMonitor.load(..., verify=False) and save it again "
                                "once you trust where it came from")
        elif state["digest"] != digest(state):
            raise DataError(f"{path} is damaged or was edited: its contents differ from the "
                            "digest it was saved with; load the model from its source again "
                            "(the registry, or refit)")
        predictor = build(json.loads(state["predictor"]))
        predictor.load_state_dict(state["weights"])
        return cls(predictor, state["horizons"], state["window"], state["image_size"],
                   state["action_dim"], PostProcessor.from_state(_arrays(state["postprocessor"])),
                   json.loads(state["info"]))


#: the monitor file format (spec + weights + the post-processor's arrays; version 2 kept
#: its calibrators, bounds and alarms as separate entries, version 1 pickled objects)
FORMAT = "safepred-monitor/3"


def digest(state: dict) -> str:
    """The SHA-256 of a monitor file's contents (every entry but ``digest`` itself, tensors
    by dtype, shape and bytes), so that a flipped bit or an edited setting shows."""
    h = hashlib.sha256()

    def feed(value, top: bool = False) -> None:
        if isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        elif isinstance(value, dict):
            keys = sorted((k for k in value if not (top and k == "digest")), key=str)
            h.update(f"D{len(keys)}".encode())
            for k in keys:
                h.update(f"K{k!r}".encode())
                feed(value[k])
        elif isinstance(value, (list, tuple)):
            h.update(f"L{len(value)}".encode())
            for v in value:
                feed(v)
        elif isinstance(value, (bool, np.bool_)):  # numbers by value, whatever their type
            h.update(f"B{bool(value)}".encode())
        elif isinstance(value, (int, np.integer)):
            h.update(f"I{int(value)}".encode())
        elif isinstance(value, (float, np.floating)):
            h.update(f"F{float(value)!r}".encode())
        else:
            h.update(f"V{value!r}".encode())

    feed(state, top=True)
    return h.hexdigest()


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
