"""The benchmark systems: image observations, true state, safety predicate, expert."""

from __future__ import annotations

from typing import Any

from safepred.errors import ConfigError
from safepred.systems.base import System

SYSTEMS = ("cartpole", "carracing", "donkey")


def make_system(name: str, image_size: int = 64, **kwargs: Any) -> System:
    """Build a system by name (``cartpole``, ``carracing``, ``donkey``)."""
    if name == "cartpole":
        from safepred.systems.cartpole import CartPole as cls
    elif name == "carracing":
        from safepred.systems.carracing import CarRacing as cls
    elif name == "donkey":
        from safepred.systems.donkey.sim import DonkeySim as cls
    else:
        raise ConfigError(f"unknown system {name!r}; choose one of {list(SYSTEMS)}")
    try:
        return cls(image_size=image_size, **kwargs)
    except TypeError as exc:
        raise ConfigError(f"bad system_kwargs for {name}: {exc}") from exc
