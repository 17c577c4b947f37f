"""safepred: calibrated safety prediction for robots driven by image-based controllers."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

__version__ = "0.1.0"
