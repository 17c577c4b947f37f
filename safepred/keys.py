"""Cache keys: a short stable hash of the settings that decide an artefact (a distilled
controller, a trained stage, a latent cache), so a changed setting never reuses a stale one."""

from __future__ import annotations

import functools
import hashlib
import importlib
import json
from importlib.metadata import version
from pathlib import Path
from typing import Any


def digest(obj: Any) -> str:
    """A short stable hash of a JSON-able value."""
    blob = json.dumps(obj, sort_keys=True, default=str).encode()
    return hashlib.blake2b(blob, digest_size=8).hexdigest()


@functools.cache
def source_digest(*packages: str) -> str:
    """A short stable hash of the source of ``packages`` (modules or whole packages, by
    import name) and of the torch and Lightning versions: what computes an artefact, so
    that an artefact trained by other code is never taken for one of this code's."""
    h = hashlib.blake2b(digest_size=8)
    for name in packages:
        module = importlib.import_module(name)
        path = Path(module.__file__)
        files = sorted(path.parent.rglob("*.py")) if path.name == "__init__.py" else [path]
        for f in files:
            h.update(f.name.encode())
            h.update(f.read_bytes())
    h.update(f"torch {version('torch')} lightning {version('lightning')}".encode())
    return h.hexdigest()
