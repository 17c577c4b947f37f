"""What a user names by a dotted path in a config (a system, a controller, a calibrator, a
predicate) is imported here, with one clear error when it does not import."""

from __future__ import annotations

import importlib
from typing import Any

from safepred.errors import ConfigError


def dotted(path: str, what: str) -> Any:
    """The object ``package.module.name`` names; ``what`` says which setting named it.

    Raises:
        ConfigError: not a dotted path, or one that does not import.
    """
    module, _, name = str(path).rpartition(".")
    if not module or not name:
        raise ConfigError(f"{what} must be a dotted path (package.module.name), got {path!r}")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"{what} {path!r} does not import ({exc}); is its package on the "
                          "Python path?") from None
