"""stable-baselines3 policies as controllers, and their trainer (``safepred.train_policy``
is its command).

An SB3 policy of any algorithm reads either the camera frames (resized and stacked, as
``PixelEnv`` gives them: what a pixels-only robot has) or the simulator's own
observations (``System.observation()``: a gymnasium env's observation vector, dict or
image).
"""

from __future__ import annotations

import inspect
from collections import deque
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from safepred.atomic import atomic_path
from safepred.controllers.base import Controller
from safepred.errors import ConfigError
from safepred.systems import canonical, make_system
from safepred.systems.base import System, resize_frame

#: what an SB3 policy reads: the camera frames, or the simulator's own observations
OBSERVATIONS = ("frames", "env")


def _discrete(system: System, env: gym.Env) -> None:
    """Give ``env`` the system's stored actions (0..n-1) as its action space."""
    if system.discrete_actions:
        env.action_space = gym.spaces.Discrete(system.discrete_actions)


class FrameStack:
    """The observation preprocessing a safepred SB3 policy on frames is trained and run
    with: frames resized to ``size`` and the last ``frames`` stacked on the channel axis
    (channel-last uint8, which SB3's CnnPolicy transposes itself); the first frame of an
    episode stands in for the ones before it."""

    def __init__(self, size: int = 64, frames: int = 2) -> None:
        self.size, self.frames = size, frames
        self.history: deque[np.ndarray] = deque(maxlen=frames)
        self.space = gym.spaces.Box(0, 255, (size, size, 3 * frames), np.uint8)

    def reset(self) -> None:
        self.history.clear()

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        self.history.append(resize_frame(frame, self.size))
        while len(self.history) < self.frames:
            self.history.appendleft(self.history[0])
        return np.concatenate(list(self.history), axis=-1)


class PixelEnv(gym.Wrapper):
    """A system seen through ``FrameStack``, the env an SB3 policy on frames is trained in."""

    def __init__(self, system: System, size: int = 64, frames: int = 2) -> None:
        super().__init__(system)
        self.observe = FrameStack(size, frames)
        self.observation_space = self.observe.space
        _discrete(system, self)

    def reset(self, **kwargs):
        self.observe.reset()
        frame, info = self.env.reset(**kwargs)
        return self.observe(frame), info

    def step(self, action):
        frame, reward, term, trunc, info = self.env.step(action)
        return self.observe(frame), reward, term, trunc, info


class ObservationEnv(gym.Wrapper):
    """A system seen through its own observations (``System.observation()``), the env an
    SB3 controller with ``observation: env`` is trained in; actions as the system stores
    them."""

    def __init__(self, system: System) -> None:
        super().__init__(system)
        self.system = system
        self.observation_space = system.own_observation_space
        _discrete(system, self)

    def reset(self, **kwargs):
        _, info = self.env.reset(**kwargs)
        return self.system.observation(), info

    def step(self, action):
        _, reward, term, trunc, info = self.env.step(action)
        return self.system.observation(), reward, term, trunc, info


def _algorithm(algo: str) -> type:
    """The SB3 algorithm class named ``algo`` (case-insensitive)."""
    import stable_baselines3

    classes = {n.lower(): getattr(stable_baselines3, n) for n in stable_baselines3.__all__
               if isinstance(getattr(stable_baselines3, n), type)}
    if algo.lower() not in classes:
        raise ConfigError(f"unknown SB3 algorithm {algo!r}; choose one of {sorted(classes)}")
    return classes[algo.lower()]


def _same_space(a: gym.Space, b: gym.Space) -> bool:
    """Whether a policy trained on ``a`` reads observations of ``b``: boxes by shape, an
    image box also channel-first (SB3 stores image spaces transposed), dicts key by key."""
    if isinstance(a, gym.spaces.Box) and isinstance(b, gym.spaces.Box):
        shape = tuple(b.shape)
        return tuple(a.shape) in (shape, (shape[-1], *shape[:-1]) if len(shape) == 3 else shape)
    if isinstance(a, gym.spaces.Dict) and isinstance(b, gym.spaces.Dict):
        return set(a.spaces) == set(b.spaces) and \
            all(_same_space(a.spaces[k], b.spaces[k]) for k in a.spaces)
    return a == b


def _acts_in(space: gym.Space, system: System) -> bool:
    """Whether a policy's action ``space`` is the one ``system`` takes (its stored actions:
    ``Discrete(n)`` from 0, or a box of ``action_dim``)."""
    if system.discrete_actions:
        return isinstance(space, gym.spaces.Discrete) and int(space.n) == system.discrete_actions
    return isinstance(space, gym.spaces.Box) and tuple(space.shape) == (system.action_dim,)


class SB3Controller(Controller):
    """A saved SB3 policy (DQN, PPO, SAC, ...) acting on frames or on the system's own
    observations.

    Args:
        path: the ``.zip`` saved by SB3.
        algo: ``dqn``, ``ppo``, ``a2c``, ``sac`` ... (the SB3 class name, lower case).
        size, frames: with ``observation="frames"``, the preprocessing it was trained with
            (they must match the policy's observation space).
        observation: ``frames`` (the camera) or ``env`` (``system.observation()``).
        system: the system it drives; needed with ``observation="env"``.
    """

    def __init__(self, path: str | Path, algo: str = "dqn", size: int = 64, frames: int = 2,
                 deterministic: bool = True, observation: str = "frames",
                 system: System | None = None) -> None:
        if observation not in OBSERVATIONS:
            raise ConfigError(f"an SB3 controller reads one of {list(OBSERVATIONS)}, "
                              f"got observation={observation!r}")
        cls = _algorithm(algo)
        if not Path(path).is_file():
            raise ConfigError(f"SB3 policy {path} does not exist")
        self.model = cls.load(str(path), device="cpu")
        if observation == "env" and system is None:
            raise ConfigError("an SB3 controller reading the env's observations needs the "
                              "system it drives")
        self.stack = FrameStack(size, frames)
        space, source = (system.own_observation_space, system.name) if observation == "env" \
            else (self.stack.space, f"size={size}, frames={frames}")
        if not _same_space(self.model.observation_space, space):
            raise ConfigError(f"SB3 policy {path} expects observations "
                              f"{self.model.observation_space}, but {source} gives {space}; "
                              f"train it with --observation {observation} on this system")
        if system is not None and not _acts_in(self.model.action_space, system):
            raise ConfigError(f"SB3 policy {path} acts in {self.model.action_space}, but "
                              f"{system.name} takes {system.action_space}; train it on this "
                              "system (e.g. CarRacing's discrete actions need "
                              "system_kwargs.continuous false)")
        self.deterministic = deterministic
        self.observation, self.system = observation, system
        self.name = f"sb3-{algo.lower()}" + ("-env" if observation == "env" else "")

    def reset(self, seed: int | None = None) -> None:
        self.stack.reset()

    def act(self, frame: np.ndarray) -> np.ndarray:
        obs = self.system.observation() if self.observation == "env" else self.stack(frame)
        action, _ = self.model.predict(obs, deterministic=self.deterministic)
        return np.asarray(action, dtype=np.float32).reshape(-1)


def train_policy(system: str, steps: int, out: str | Path, algo: str = "dqn",
                 observation: str = "frames", size: int = 64, frames: int = 2, seed: int = 0,
                 system_kwargs: dict[str, Any] | None = None, buffer_size: int = 50_000,
                 max_steps: int = 500) -> Path:
    """Train an SB3 policy of ``algo`` on ``system`` (a name or class path) from its frames
    (CnnPolicy) or its own observations (MlpPolicy, MultiInputPolicy for dict spaces), and
    save it at ``out``. CarRacing's DQN uses its 5 discrete actions."""
    from stable_baselines3.common.logger import Logger

    if observation not in OBSERVATIONS:
        raise ConfigError(f"--observation is one of {list(OBSERVATIONS)}, got {observation!r}")
    cls = _algorithm(algo)
    kwargs = dict(system_kwargs or {})
    if canonical(system) == "carracing" and algo.lower() == "dqn":
        kwargs.setdefault("continuous", False)
    env = make_system(system, size, **kwargs)
    if observation == "frames":
        wrapped: gym.Env = PixelEnv(env, size, frames)
        policy = "CnnPolicy"
    else:
        wrapped = ObservationEnv(env)
        policy = "MultiInputPolicy" if isinstance(wrapped.observation_space, gym.spaces.Dict) \
            else "MlpPolicy"
    wrapped = gym.wrappers.TimeLimit(wrapped, max_episode_steps=max_steps)
    params = inspect.signature(cls).parameters
    extra = {k: v for k, v in (("buffer_size", buffer_size),
                               ("learning_starts", min(1000, steps))) if k in params}
    try:
        try:
            model = cls(policy, wrapped, seed=seed, verbose=0, device="cpu", **extra)
        except (AssertionError, ValueError) as exc:  # SB3's own checks, e.g. DQN on a Box
            line = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ConfigError(f"SB3 {cls.__name__} cannot train on {env.name}'s "
                              f"{wrapped.action_space} actions and {observation}: "
                              f"{line}") from None
        # a logger that writes nothing: SB3's default makes a /tmp/SB3-<time> folder per run
        model.set_logger(Logger(folder=None, output_formats=[]))
        model.learn(total_timesteps=steps, progress_bar=False)
    finally:
        env.close()

    out = Path(out)
    with atomic_path(out) as tmp, open(tmp, "wb") as f:  # a file: SB3 adds no suffix
        model.save(f)
    return out
