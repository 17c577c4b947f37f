"""safepred: calibrated safety prediction for robots driven by image-based controllers."""

import os
from importlib.metadata import PackageNotFoundError, version

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
# MLflow's usage telemetry is off unless the user turns it on (MLFLOW_DISABLE_TELEMETRY=false)
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

try:
    __version__ = version("safepred")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"


def load(uri: str, verify: bool = True):
    """Load a registered model (``models:/safepred-donkey@champion``), a run's model or a
    saved monitor file as a ``SafetyMonitor``, its files read as data and checked against
    their checksums (``safepred.registry.load``; ``verify`` False admits a model saved
    before checksums)."""
    from safepred.registry import load as _load

    return _load(uri, verify)
