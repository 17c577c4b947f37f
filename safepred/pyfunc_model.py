"""The MLflow pyfunc model of a fitted pipeline, logged as code (MLflow's models-from-code).

MLflow stores this file with the model and runs it on load instead of unpickling an object;
the monitor itself is a weights-only file (``SafetyMonitor.save``), so loading a registered
model never unpickles code. ``predict({"images": ..., "actions": ...})`` returns one row
per (window, horizon) with p_safe, lower, upper, label, alarm, out_of_domain (the
window lies outside the model's valid input domain: never labelled safe) and shifted (its
last frame is flagged by the shift score; the alarm then follows ``monitor.when_shifted``)
and adapted (MEMO adapted the head to the window: ``monitor.memo``) and reason (why the
alarm was forced: the valid input domain's rule, or "" where the model answered).
MLflow's loader runs this file; ``safepred.load`` reads the same model as data instead.
"""

from __future__ import annotations

import os

import mlflow
from mlflow.pyfunc import PythonModel

from safepred.errors import DataError
from safepred.monitor import SafetyMonitor


def _pixels(images):
    """Integer frames as uint8: JSON, as MLflow's serving sends it, carries pixels as
    integers (int64 once parsed); values outside 0..255 are not pixels and are refused."""
    import numpy as np

    x = np.asarray(images)
    if np.issubdtype(x.dtype, np.integer) and x.dtype != np.uint8:
        if x.size and (x.min() < 0 or x.max() > 255):
            raise DataError(f"integer images must lie in 0..255, got values in [{x.min()}, "
                            f"{x.max()}]; pass uint8 frames or floats in [0, 1]")
        x = x.astype(np.uint8)
    return x


def _served_error(line: str, internal: bool = False):
    """A 400 whose message stays ``line``: MLflow's scoring server rewrites the message of
    any error from ``predict`` to "Failed to predict data '<the whole input>'. Error: ...",
    which echoes the request back (megabytes of pixels) around the one line that matters."""
    from mlflow.exceptions import INTERNAL_ERROR, INVALID_PARAMETER_VALUE, MlflowException

    class ServedError(MlflowException):
        @property
        def message(self) -> str:
            return line

        @message.setter
        def message(self, value: str) -> None:  # the server's rewrite is dropped
            pass

    return ServedError(line, error_code=INTERNAL_ERROR if internal else INVALID_PARAMETER_VALUE)


class SafepredModel(PythonModel):
    """pyfunc wrapper around a ``SafetyMonitor``: ``{"images": (B, m, H, W, 3), "actions":
    (B, m, A)}`` is a batch of unrelated windows, each answered on its own (nothing
    adapts); ``{"images": (T, H, W, 3), "actions": (T, A)}`` is one whole drive, a stream,
    answered as the monitor's loop would (``predict_episode``: the normalisation and the
    camera mount's check follow it), its windows named by the step they end at."""

    monitor: SafetyMonitor

    def load_context(self, context) -> None:
        self.monitor = SafetyMonitor.load(context.artifacts["monitor"])

    def predict(self, context, model_input, params=None):
        try:
            return self._predict(model_input)
        except Exception as exc:
            if os.environ.get("_MLFLOW_IS_IN_SERVING_ENVIRONMENT") == "true":
                # served: a 400 whose message is this one line, not a 500-style report
                # with a traceback and the server's file paths
                if isinstance(exc, DataError):
                    raise _served_error(str(exc)) from None
                raise _served_error(f"internal error ({type(exc).__name__}); no answer: treat "
                                    "as unsafe", internal=True) from None
            raise

    def _predict(self, model_input):
        import pandas as pd

        if not isinstance(model_input, dict):
            raise DataError("pass a dict {'images': array, 'actions': array}, got "
                            f"{type(model_input).__name__}")
        missing = [k for k in ("images", "actions") if k not in model_input]
        if missing:
            raise DataError(f"the input has no {' and no '.join(map(repr, missing))}; pass a "
                            "dict {'images': (B, m, H, W, 3) array, 'actions': (B, m, A) array}")
        import numpy as np

        try:
            images = np.asarray(model_input["images"])
        except (TypeError, ValueError):  # ragged nested lists
            images = None
        if images is None or images.ndim == 0 or images.dtype == object:
            raise DataError("images must be an array of windows (B, m, H, W, 3) or one "
                            "drive's frames (T, H, W, 3), got "
                            f"{type(model_input['images']).__name__}"
                            f"{'' if images is None else ' of shape ' + str(images.shape)}")
        images = _pixels(images)
        if len(images) == 0:
            raise DataError("the input holds no window (a batch of 0); pass at least one")
        first = 0
        if images.ndim == 4:  # one whole drive (T, H, W, 3): a stream, answered as step
            out = self.monitor.predict_episode(images, np.asarray(model_input["actions"]))
            if not out:
                raise DataError(f"a drive of {len(images)} frames is shorter than the "
                                f"model's window of {self.monitor.window}; send more frames")
            first = self.monitor.window - 1  # each window named by the step it ends at
        else:
            out = self.monitor.predict(images, model_input["actions"])
        rows = []
        for i in range(out["p_safe"].shape[0]):
            for j, k in enumerate(self.monitor.horizons):
                rows.append({"window": first + i, "horizon": k, "p_safe": out["p_safe"][i, j],
                             "lower": out["lower"][i, j], "upper": out["upper"][i, j],
                             "label": "safe" if out["safe"][i, j] else "unsafe",
                             "alarm": bool(out["alarm"][i, j]),
                             "out_of_domain": bool(out["out_of_domain"][i])
                             if "out_of_domain" in out else False,
                             "shifted": bool(out["shifted"][i]) if "shifted" in out else False,
                             "adapted": bool(out["adapted"][i]) if "adapted" in out else False,
                             "reason": str(out["reason"][i])})
        return pd.DataFrame(rows)


mlflow.models.set_model(SafepredModel())
