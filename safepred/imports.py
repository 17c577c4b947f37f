"""What a user names by a dotted path in a config (a system, a controller, a calibrator, a
predicate) is imported here, with one clear error when it does not import."""

from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path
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
        head = module.split(".")[0]
        top = importlib.util.find_spec(head) if head != module else None
        found = Path(top.origin).resolve() if top is not None and top.origin else None
        installed = found is not None and head != "safepred" and \
            any(p.name in ("site-packages", "dist-packages") for p in found.parents)
        where = f" ({head} is {found}, an installed package of that name: run from the " \
            "folder that holds yours, with python -m)" if installed else ""
        raise ConfigError(f"{what} {path!r} does not import ({exc}){where}; is its package on "
                          "the Python path?") from None
