"""The controller interface and perturbations that make both outcomes occur."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np


def noise_rng(seed: int) -> np.random.Generator:
    """The generator of a perturbation's noise for ``seed``.

    Streams of one episode seed: the root ``SeedSequence(seed)``, i.e.
    ``default_rng(seed)``, is the base controller's (``RandomController``); its first
    spawned child, ``SeedSequence(seed).spawn(1)[0]``, is the perturbation noise of
    ``NoisyController``. The two are independent, and both fixed by ``seed``.

    Args:
        seed: the episode seed given to ``reset`` (or the constructor).

    Returns:
        A generator drawing from the noise stream.
    """
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])


class Controller(ABC):
    """Acts from camera frames only: ``act(frame) -> action``; ``reset`` between episodes."""

    name: str = "controller"

    def reset(self, seed: int | None = None) -> None:  # noqa: B027 (optional hook)
        """Forget the previous episode (frame history, noise state)."""

    @abstractmethod
    def act(self, frame: np.ndarray) -> np.ndarray:
        """The action for a uint8 (H, W, 3) frame, as a float32 vector."""


class RandomController(Controller):
    """Uniformly random actions (a floor for quality, and a benchmark baseline)."""

    name = "random"

    def __init__(self, action_dim: int, discrete_actions: int = 0, low=None, high=None,
                 seed: int = 0) -> None:
        self.action_dim, self.discrete = action_dim, discrete_actions
        self.low = np.full(action_dim, -1.0) if low is None else np.asarray(low, np.float64)
        self.high = np.full(action_dim, 1.0) if high is None else np.asarray(high, np.float64)
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def act(self, frame: np.ndarray) -> np.ndarray:
        if self.discrete:
            return np.array([self.rng.integers(self.discrete)], np.float32)
        return self.rng.uniform(self.low, self.high).astype(np.float32)


class NoisyController(Controller):
    """A perturbed controller: Gaussian action noise, random actions, a steering bias.

    Args:
        base: the controller to perturb.
        noise: std of Gaussian noise added to continuous actions (an Ornstein-Uhlenbeck
            process with ``noise_corr`` correlation, so errors persist like real drift).
        epsilon: chance of replacing the action with a random one.
        steer_bias: constant added to the first action component (a mis-trimmed servo).
        action_bias: constants added to every action component (e.g. a stuck throttle).
        low, high: action bounds for clipping; ``discrete_actions`` > 0 for integer actions.
        seed: seeds the noise through ``noise_rng``, a stream independent of the base
            controller's for the same seed (``reset(seed)`` reseeds both).
    """

    def __init__(self, base: Controller, noise: float = 0.0, epsilon: float = 0.0,
                 steer_bias: float = 0.0, noise_corr: float = 0.9, low=None, high=None,
                 discrete_actions: int = 0, seed: int = 0,
                 action_bias: list[float] | None = None) -> None:
        self.base, self.noise, self.epsilon, self.steer_bias = base, noise, epsilon, steer_bias
        self.action_bias = None if action_bias is None else np.asarray(action_bias, np.float32)
        self.noise_corr = noise_corr
        self.low, self.high, self.discrete = low, high, discrete_actions
        self.name = f"{base.name}+noise{noise}+eps{epsilon}+bias{steer_bias}"
        if action_bias is not None:
            self.name += f"+abias{list(action_bias)}"
        self.rng = noise_rng(seed)
        self._drift = 0.0

    def reset(self, seed: int | None = None) -> None:
        self.base.reset(seed)
        if seed is not None:
            self.rng = noise_rng(seed)
        self._drift = 0.0

    def act(self, frame: np.ndarray) -> np.ndarray:
        a = np.array(self.base.act(frame), dtype=np.float32)
        if self.discrete:
            if self.rng.random() < self.epsilon:
                a[0] = self.rng.integers(self.discrete)
            return a
        if self.noise > 0:
            shape = a.shape
            self._drift = self.noise_corr * self._drift + np.sqrt(
                1 - self.noise_corr**2
            ) * self.rng.normal(0, self.noise, shape)
            a = a + self._drift
        a[0] += self.steer_bias
        if self.action_bias is not None:
            a = a + self.action_bias
        if self.epsilon > 0 and self.rng.random() < self.epsilon:
            a = self.rng.uniform(self.low, self.high).astype(np.float32)
        if self.low is not None:
            a = np.clip(a, self.low, self.high)
        return a.astype(np.float32)


class FunctionController(Controller):
    """A user's function ``frame -> action`` as a controller (``collect.controllers``'s
    ``kind``: its dotted path)."""

    def __init__(self, fn, name: str = "function") -> None:
        self.fn, self.name = fn, name

    def act(self, frame: np.ndarray) -> np.ndarray:
        return np.asarray(self.fn(frame), np.float32).reshape(-1)
