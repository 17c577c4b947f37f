"""safepred: calibrated safety prediction for robots driven by image-based controllers."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

__version__ = "0.1.0"


def load(uri: str):
    """Load a registered model (``models:/safepred-donkey@champion``) as a SafetyMonitor."""
    from safepred.tracking import load as _load

    return _load(uri)
