"""The controllers of a collection: the distilled policy trained once and cached, each
episode's controller built with its perturbations, and the weighted mix's assignment."""

from __future__ import annotations

import dataclasses
import inspect
import os
import shutil
from pathlib import Path

import numpy as np

from safepred.atomic import atomic_path
from safepred.collection.config import CollectConfig, ControllerConfig
from safepred.controllers.base import (
    Controller,
    FunctionController,
    NoisyController,
    RandomController,
)
from safepred.controllers.cnn import ImagePolicyController
from safepred.controllers.distill import distill
from safepred.errors import ConfigError
from safepred.imports import dotted
from safepred.keys import digest
from safepred.systems import make_system
from safepred.systems.base import System


def controller_cache(cfg: CollectConfig) -> Path:
    """Where the distilled policy for this system and distillation config is kept."""
    key = digest({"system": cfg.system, "kwargs": cfg.system_kwargs,
                   "size": cfg.image_size, "distill": dataclasses.asdict(cfg.distill)})
    return Path(cfg.root) / "controllers" / f"distilled-{key}.pt"


def share_controller(source: CollectConfig, target: CollectConfig) -> None:
    """Give ``target`` the distilled policy of ``source`` (fresh or shifted episodes of the
    controller whose safety is predicted, not a policy distilled anew), unless it has one."""
    policy, copy = controller_cache(source), controller_cache(target)
    if policy.is_file() and not copy.is_file():
        with atomic_path(copy) as tmp:
            shutil.copyfile(policy, tmp)


def prepare_controllers(cfg: CollectConfig) -> None:
    """Train the distilled policy once (cached under ``root/controllers``)."""
    if not any(c.kind == "distilled" for c in cfg.controllers):
        return
    path = controller_cache(cfg)
    if path.is_file():
        return
    system = make_system(cfg.system, cfg.image_size, **cfg.system_kwargs)
    d = cfg.distill
    learner = distill(system, d.iterations, d.episodes_per_iteration, d.max_steps, d.epochs,
                      d.frames, d.policy_size, d.beta, d.expert_noise, seed=d.seed,
                      progress=cfg.progress)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{path.name}-{os.getpid()}")
    learner.save(tmp)
    tmp.replace(path)
    system.close()


def build_controller(spec: ControllerConfig, cfg: CollectConfig, system: System,
                     seed: int) -> Controller:
    """The controller of ``spec``, wrapped in its perturbations."""
    discrete = system.discrete_actions
    low = None if discrete else system.action_space.low
    high = None if discrete else system.action_space.high
    if spec.kind == "distilled":
        base: Controller = ImagePolicyController.load(controller_cache(cfg))
    elif spec.kind == "sb3":
        # stable-baselines3 is imported only by collections that drive its policies
        from safepred.controllers.sb3 import SB3Controller

        if not spec.path:
            raise ConfigError("a controller of kind sb3 needs `path` to a saved SB3 zip")
        base = SB3Controller(spec.path, spec.algo, cfg.image_size, spec.frames,
                             observation=spec.observation, system=system)
    elif spec.kind == "random":
        base = RandomController(system.action_dim, discrete, low, high, seed)
    else:
        base = custom_controller(spec, system, seed)
    if spec.noise or spec.epsilon or spec.steer_bias or spec.action_bias:
        if spec.action_bias is not None and len(spec.action_bias) != system.action_dim:
            raise ConfigError(f"action_bias needs {system.action_dim} values for {cfg.system}")
        return NoisyController(base, spec.noise, spec.epsilon, spec.steer_bias, spec.noise_corr,
                               low=low, high=high, discrete_actions=discrete, seed=seed,
                               action_bias=spec.action_bias)
    return base


def custom_controller(spec: ControllerConfig, system: System, seed: int) -> Controller:
    """A controller of the user's, named by the dotted path ``spec.kind``."""
    obj, name = dotted(spec.kind, "controller"), spec.kind.rpartition(".")[2]
    kwargs = dict(spec.options or {})
    if isinstance(obj, type) and issubclass(obj, Controller):
        params = inspect.signature(obj).parameters
        for key, value in (("system", system), ("seed", seed)):
            if key in params and key not in kwargs:
                kwargs[key] = value
        try:
            return obj(**kwargs)
        except TypeError as exc:
            raise ConfigError(f"controller {spec.kind}: {exc}") from None
    if callable(obj) and not isinstance(obj, type):
        if kwargs:
            raise ConfigError(f"controller {spec.kind} is a function: it takes no options")
        return FunctionController(obj, name)
    raise ConfigError(f"controller {spec.kind!r} is neither a safepred Controller subclass "
                      "nor a function frame -> action")


def assign_controllers(cfg: CollectConfig, n: int | None = None) -> list[int]:
    """Controller index of each of ``n`` (default ``cfg.episodes``) episodes: weighted,
    interleaved, deterministic."""
    w = np.array([c.weight for c in cfg.controllers], float)
    if (w < 0).any() or w.sum() <= 0:
        raise ConfigError("controller weights must be >= 0 and not all 0")
    counts = np.zeros(len(w))
    out = []
    for _ in range(cfg.episodes if n is None else n):
        i = int(np.argmin((counts + 1) / np.where(w > 0, w, np.inf)))
        counts[i] += 1
        out.append(i)
    return out

