"""Architectures as data: rebuild a model from a JSON spec, never by unpickling code.

A class decorated with ``@buildable`` records the arguments it was built with;
``spec_of(model)`` returns them as plain JSON (nested modules as nested specs) and
``build(spec)`` makes the same architecture again, from the registered classes only, so a
saved model is a spec plus a ``state_dict`` that ``torch.load(weights_only=True)`` reads.

>>> from safepred.models import VAE
>>> spec_of(build(spec_of(VAE(16, 8))))["kwargs"]["latent_dim"]
8
"""

from __future__ import annotations

import functools
import inspect
from typing import Any

from torch import nn

#: the classes a spec may name
BUILDABLE: dict[str, type[nn.Module]] = {}


def buildable(cls: type[nn.Module]) -> type[nn.Module]:
    """Record the constructor arguments of ``cls`` (and register it for ``build``)."""
    init = cls.__init__
    signature = inspect.signature(init)

    @functools.wraps(init)
    def __init__(self, *args, **kwargs):
        bound = signature.bind(self, *args, **kwargs)
        bound.apply_defaults()
        init(self, *args, **kwargs)
        if type(self) is cls:
            arguments = dict(bound.arguments)
            arguments.pop("self")
            object.__setattr__(self, "_init_arguments", arguments)

    cls.__init__ = __init__
    BUILDABLE[cls.__name__] = cls
    return cls


def _encode(value: Any, where: str) -> Any:
    if isinstance(value, nn.Module):
        return {"module": spec_of(value)}
    if isinstance(value, (list, tuple)):
        return [_encode(v, where) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"{where}: argument of type {type(value).__name__} cannot be stored in a spec")


def spec_of(model: nn.Module) -> dict[str, Any]:
    """The JSON spec of a ``@buildable`` model: its class name and constructor arguments."""
    arguments = getattr(model, "_init_arguments", None)
    if arguments is None:
        raise TypeError(f"{type(model).__name__} is not @buildable: it cannot be saved as a spec")
    name = type(model).__name__
    return {"class": name,
            "kwargs": {k: _encode(v, f"{name}.{k}") for k, v in arguments.items()}}


def _decode(value: Any) -> Any:
    if isinstance(value, dict) and set(value) == {"module"}:
        return build(value["module"])
    if isinstance(value, list):
        return [_decode(v) for v in value]
    return value


def build(spec: dict[str, Any]) -> nn.Module:
    """A fresh (untrained) model of the architecture ``spec`` describes.

    Raises:
        ValueError: the spec names a class that is not registered.
    """
    name = spec.get("class") if isinstance(spec, dict) else None
    if name not in BUILDABLE:
        raise ValueError(f"model spec names {name!r}, not one of {sorted(BUILDABLE)}")
    return BUILDABLE[name](**{k: _decode(v) for k, v in spec.get("kwargs", {}).items()})
