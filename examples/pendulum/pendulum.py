"""What safety is for gymnasium's ``Pendulum-v1`` (a package none of us wrote), as a user
writes it: the predicate, the true state and a privileged expert, each ``(env, obs,
info)``. The pendulum starts at a random angle; its torque (at most 2) cannot lift it
from below, so a controller keeps it upright only from where it can."""

from __future__ import annotations

import numpy as np

#: safe while the pendulum stays within this angle of upright (radians): 120 degrees
SAFE_ANGLE = 2 * np.pi / 3


def angle(obs) -> float:
    """The angle from upright, in (-pi, pi]."""
    return float(np.arctan2(obs[1], obs[0]))


def upright(env, obs, info) -> bool:
    """Safe iff within ``SAFE_ANGLE`` of upright."""
    return bool(abs(angle(obs)) <= SAFE_ANGLE)


def state(env, obs, info) -> np.ndarray:
    """The true state: angle and angular velocity."""
    return np.array([angle(obs), float(obs[2])], np.float32)


def expert(env, obs, info) -> np.ndarray:
    """A PD law towards upright, within the torque limit."""
    return np.clip(np.array([-8.0 * angle(obs) - 1.5 * float(obs[2])], np.float32), -2.0, 2.0)
