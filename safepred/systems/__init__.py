"""The benchmark systems: image observations, true state, safety predicate, expert.

A system is named in ``collect.system`` by a short name (the built-ins below) or by the
class path of any ``System`` subclass (``mypkg.robot.MyRobot``), so a system of one's
own touches no file of the package.
"""

from __future__ import annotations

import inspect
from typing import Any

from safepred.errors import ConfigError
from safepred.imports import dotted
from safepred.systems.base import System
from safepred.systems.gym_env import GymnasiumSystem

__all__ = ["BUILTIN", "SYSTEMS", "GymnasiumSystem", "System", "frame_rate", "make_system",
           "system_class"]

#: the built-in systems' short names and their classes
BUILTIN = {"cartpole": "safepred.systems.cartpole.CartPole",
           "carracing": "safepred.systems.carracing.CarRacing",
           "donkey": "safepred.systems.donkey.sim.DonkeySim",
           "gymnasium": "safepred.systems.gym_env.GymnasiumSystem"}
SYSTEMS = tuple(BUILTIN)


def system_class(spec: str) -> type[System]:
    """The ``System`` subclass a short name or a class path names.

    Raises:
        ConfigError: an unknown name, a path that does not import, or a class that is no
            ``System``.
    """
    path = BUILTIN.get(spec, spec)
    if not isinstance(path, str) or "." not in path:
        raise ConfigError(f"unknown system {spec!r}; choose one of {list(SYSTEMS)} or give the "
                          "class path of a safepred.systems.base.System subclass "
                          "(package.module.Class)")
    cls = dotted(path, "system")
    if not (isinstance(cls, type) and issubclass(cls, System)):
        raise ConfigError(f"system {spec!r} is not a subclass of "
                          "safepred.systems.base.System")
    return cls


def canonical(spec: str) -> str:
    """A built-in's short name for its class path too (one spelling, one provenance)."""
    return next((k for k, v in BUILTIN.items() if v == spec), spec)


def system_name(spec: str, kwargs: dict[str, Any] | None = None) -> str:
    """What a system's runs, experiment and registered model are named after: a
    built-in's short name, ``gymnasium-<env id>`` for a gymnasium env, else the class
    path."""
    spec = canonical(spec)
    if spec == "gymnasium":
        env = str((kwargs or {}).get("env_id", "")).replace("/", "-").replace(":", "-")
        return f"gymnasium-{env}" if env else spec
    return spec


def make_system(name: str, image_size: int = 64, **kwargs: Any) -> System:
    """Build a system by short name or class path (``system_class``)."""
    cls = system_class(name)
    try:
        inspect.signature(cls).bind(image_size=image_size, **kwargs)
    except TypeError as exc:
        raise ConfigError(f"bad system_kwargs for {name}: {exc}") from None
    return cls(image_size=image_size, **kwargs)


def frame_rate(spec: str, image_size: int = 64, kwargs: dict[str, Any] | None = None
               ) -> float | None:
    """Steps per second of the system ``spec`` with ``kwargs`` (``System.fps``)."""
    system = make_system(spec, image_size, **(kwargs or {}))
    try:
        return system.fps
    finally:
        system.close()
