"""Cache keys: a short stable hash of the settings that decide an artefact (a distilled
controller, a trained stage, a latent cache), so a changed setting never reuses a stale one."""

from __future__ import annotations

import hashlib
import json
from typing import Any


def digest(obj: Any) -> str:
    """A short stable hash of a JSON-able value."""
    blob = json.dumps(obj, sort_keys=True, default=str).encode()
    return hashlib.blake2b(blob, digest_size=8).hexdigest()
