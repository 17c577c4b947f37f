"""Shared fixtures: tiny configs and stores generated on the fly."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import pytest  # noqa: E402

from safepred.cli import build  # noqa: E402
from safepred.collect import CollectConfig, collect  # noqa: E402


def tiny_config(tmp_path, system="donkey", **overrides) -> CollectConfig:
    """A collection small enough for a unit test (a few seconds)."""
    raw = {
        "system": system,
        "root": str(tmp_path / system),
        "episodes": 3,
        "max_steps": 25,
        "image_size": 32,
        "progress": False,
        "distill": {"iterations": 1, "episodes_per_iteration": 1, "max_steps": 30, "epochs": 1},
        "controllers": [{"kind": "distilled"}, {"kind": "distilled", "noise": 0.3}],
    }
    raw.update(overrides)
    return build(CollectConfig, raw, "collect")


@pytest.fixture(scope="session")
def donkey_store(tmp_path_factory):
    """A tiny donkey collection: simulator -> Tub v2 -> decoded episode store."""
    cfg = tiny_config(tmp_path_factory.mktemp("donkey"))
    return cfg, collect(cfg)
