"""``GymnasiumSystem``: any registered gymnasium env as a system, named in one config.

    collect:
      system: gymnasium                      # or safepred.systems.GymnasiumSystem
      system_kwargs:
        env_id: Pendulum-v1
        safe: mypkg.robot.upright            # (env, obs, info) -> bool: the property phi
        state: mypkg.robot.state             # optional (env, obs, info) -> 1-D floats
        expert: mypkg.robot.expert           # optional (env, obs, info) -> action
        termination: failure                 # or: unsafe (a termination fails only if unsafe)

Frames come from the env's ``render()`` in ``render_mode="rgb_array"``, cropped (``crop``:
rows and columns kept) and area-resized to ``image_size``. The true state is ``state``'s
vector, or the observation itself when it is a flat vector. Everything is checked when
the system is built, before any episode is written: the env renders RGB frames, the
predicate returns a bool, the action space is ``Discrete`` or a 1-D ``Box``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from safepred.errors import ConfigError
from safepred.imports import dotted
from safepred.systems.base import System, resize_frame

#: what a termination means: always a failure (absorbing), or one only if its state is unsafe
TERMINATIONS = ("failure", "unsafe")


class GymnasiumSystem(System):
    """A registered gymnasium env, its safety predicate and (optionally) its true state and
    a privileged expert, each a dotted path to a callable ``(env, obs, info)`` (module doc).

    Args:
        image_size: side of the square frames.
        env_id: the registered env (``gymnasium.make``'s id).
        safe: the predicate phi: ``(env, obs, info) -> bool``.
        state: ``(env, obs, info) -> 1-D float array``, the true state (state oracle,
            state supervision); None: the observation when it is a flat vector.
        expert: ``(env, obs, info) -> action`` for distilled controllers; None: none.
        termination: ``failure`` (a termination is absorbing) or ``unsafe``.
        env_kwargs: ``gymnasium.make``'s keyword arguments.
        wrappers: gymnasium wrappers applied in order, each a dotted path or
            ``{"class_path": ..., "init_args": {...}}``.
        crop: [top, bottom, left, right] of the render kept (None: all of it).
        state_names: names of the state's entries (None: s0, s1, ...).
        ground_camera: the render looks ahead over the ground to a horizon
            (``System.ground_camera``: the mount check lets the ground slide).
    """

    def __init__(self, image_size: int = 64, env_id: str = "", safe: str = "",
                 state: str | None = None, expert: str | None = None,
                 termination: str = "failure", env_kwargs: dict[str, Any] | None = None,
                 wrappers: list[Any] | None = None, crop: list[int] | None = None,
                 state_names: list[str] | None = None, ground_camera: bool = False) -> None:
        super().__init__(image_size)
        if not env_id:
            raise ConfigError("the gymnasium system needs system_kwargs.env_id (a registered "
                              "env, e.g. Pendulum-v1)")
        if not safe:
            raise ConfigError("the gymnasium system needs system_kwargs.safe: a dotted path to "
                              "the predicate (env, obs, info) -> bool")
        if termination not in TERMINATIONS:
            raise ConfigError(f"system_kwargs.termination must be one of {list(TERMINATIONS)}, "
                              f"got {termination!r}")
        self.name = env_id
        self.ground_camera = bool(ground_camera)
        self.termination_implies_failure = termination == "failure"
        self._safe: Callable = dotted(safe, "system_kwargs.safe")
        self._state: Callable | None = dotted(state, "system_kwargs.state") if state else None
        self._expert: Callable | None = dotted(expert, "system_kwargs.expert") if expert \
            else None
        if crop is not None and (len(crop) != 4 or crop[0] >= crop[1] or crop[2] >= crop[3]):
            raise ConfigError(f"system_kwargs.crop is [top, bottom, left, right] of the render "
                              f"with top < bottom and left < right, got {crop}")
        self.crop = list(crop) if crop else None
        try:
            env = gym.make(env_id, render_mode="rgb_array", **(env_kwargs or {}))
        except Exception as exc:  # gymnasium's own errors, and its env checker's asserts
            line = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
            raise ConfigError(f"gymnasium cannot make {env_id!r}: {line}") from None
        for spec in wrappers or []:
            path, kwargs = (spec.get("class_path"), spec.get("init_args") or {}) \
                if isinstance(spec, dict) else (spec, {})
            env = dotted(path, "system_kwargs.wrappers")(env, **kwargs)
        self.env = env
        self.action_space = env.action_space
        space = env.action_space
        self._start = 0
        if isinstance(space, gym.spaces.Discrete):
            self.action_dim, self.discrete_actions = 1, int(space.n)
            self._start = int(space.start)  # actions are stored 0..n-1
        elif isinstance(space, gym.spaces.Box) and len(space.shape) == 1 and \
                np.isfinite(space.low).all() and np.isfinite(space.high).all():
            self.action_dim, self.discrete_actions = int(space.shape[0]), 0
        else:
            raise ConfigError(f"{env_id}'s action space {space} is not supported: a Discrete "
                              "one or a bounded 1-D Box")
        self._obs, self._info = None, {}
        frame, info = self.reset(seed=0)  # every check before any episode is written
        n = len(info["state"])
        self.state_names = tuple(state_names) if state_names else \
            tuple(f"s{i}" for i in range(n))
        if len(self.state_names) != n:
            raise ConfigError(f"system_kwargs.state_names names {len(self.state_names)} "
                              f"entries; the state has {n}")

    def _frame(self) -> np.ndarray:
        frame = self.env.render()
        if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[2] not in (3, 4) \
                or frame.dtype != np.uint8:
            raise ConfigError(f"{self.name} does not render RGB frames in render_mode "
                              f"'rgb_array' (got {type(frame).__name__} "
                              f"{getattr(frame, 'shape', '')} {getattr(frame, 'dtype', '')}); "
                              "a system needs uint8 (H, W, 3) camera frames")
        frame = np.ascontiguousarray(frame[..., :3])
        if self.crop:
            top, bottom, left, right = self.crop
            frame = np.ascontiguousarray(frame[top:bottom, left:right])
        self.camera_aspect = frame.shape[1] / frame.shape[0]  # read as a square frame
        return resize_frame(frame, self.image_size)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._obs, self._info = self.env.reset(seed=seed, options=options)
        return self._frame(), self.info()

    def step(self, action):
        a = np.asarray(action).reshape(-1)
        act = int(a[0]) + self._start if self.discrete_actions else \
            a.astype(self.action_space.dtype)
        self._obs, reward, terminated, truncated, self._info = self.env.step(act)
        return self._frame(), reward, terminated, truncated, self.info()

    @property
    def fps(self) -> float | None:
        """Steps per second: one over the env's time step ``dt`` where it has one
        (Pendulum, Acrobot, MuJoCo), else its ``render_fps`` (None where it gives neither;
        a frame-skipping wrapper is not seen)."""
        dt = getattr(self.env.unwrapped, "dt", None)
        if isinstance(dt, (int, float)) and dt > 0:
            return 1.0 / dt
        return self.env.metadata.get("render_fps")

    @property
    def own_observation_space(self) -> gym.Space:
        """The env's observation space (after the configured wrappers)."""
        return self.env.observation_space

    def observation(self) -> Any:
        """The env's own observation of the current step, as ``env.step`` returned it."""
        return self._obs

    def state(self) -> np.ndarray:
        if self._state is not None:
            s = np.asarray(self._state(self.env, self._obs, self._info), np.float32)
        elif isinstance(self._obs, np.ndarray) and self._obs.ndim == 1:
            s = self._obs.astype(np.float32)
        else:
            raise ConfigError(f"{self.name}'s observation is not a flat vector, so it cannot "
                              "be the true state: give system_kwargs.state, a dotted path to "
                              "(env, obs, info) -> 1-D floats")
        if s.ndim != 1 or not np.isfinite(s).all():
            raise ConfigError(f"the state of {self.name} must be a 1-D vector of finite "
                              f"numbers, got {s.shape}")
        return s

    def is_safe(self, state: np.ndarray) -> bool:
        """The user's predicate on the env as it stands (it reads ``env``, ``obs`` and
        ``info``, not ``state``)."""
        safe = self._safe(self.env, self._obs, self._info)
        if not isinstance(safe, (bool, np.bool_)):
            raise ConfigError(f"the safety predicate of {self.name} must return a bool, got "
                              f"{type(safe).__name__} {safe!r:.40}")
        return bool(safe)

    def expert_action(self) -> np.ndarray:
        if self._expert is None:
            raise ConfigError(f"{self.name} has no expert (system_kwargs.expert) to distil a "
                              "controller from; use controllers of kind random, sb3 or your "
                              "own class")
        action = self.action_vector(self._expert(self.env, self._obs, self._info))
        return action - self._start if self.discrete_actions else action  # stored 0..n-1

    def close(self) -> None:
        self.env.close()
