"""CarRacing from pixels: safe iff the car's centre lies on a road tile of the track."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from safepred.systems.base import System, resize_frame

ZOOM_FRAMES = 50  # the env animates a zoom-in during its first second (50 frames)


def points_in_quads(point: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """Which convex quads (T, 4, 2) contain ``point`` (2,), whatever their winding."""
    edges = np.roll(quads, -1, axis=1) - quads
    rel = point[None, None, :] - quads
    cross = edges[..., 0] * rel[..., 1] - edges[..., 1] * rel[..., 0]
    return np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)


class CarRacing(System):
    """gymnasium ``CarRacing-v3`` (continuous actions: steer, gas, brake).

    Going off road does not end an episode (only leaving the playfield or finishing a lap
    does). ``reset`` runs through the zoom-in frames so every observation is at full zoom.

    Args:
        image_size: side of the square observation (the env draws 96x96).
        target_speed: the expert's cruising speed (box2d units).
        lookahead: the expert's pure-pursuit lookahead, in track points.
        randomize_appearance: the env's own domain randomisation (new grass and road
            colours every episode): the out-of-distribution frames of the shift evaluation.
    """

    name = "carracing"
    randomizes = True
    state_names = ("x", "y", "angle", "vx", "vy", "omega")
    action_dim = 3
    # a finished lap also terminates: only an end off the road (out of the playfield) fails
    termination_implies_failure = False

    #: gymnasium's frame rate for the env: one step per frame
    metadata = {"render_fps": 50}

    def __init__(self, image_size: int = 64, target_speed: float = 45.0, lookahead: int = 4,
                 continuous: bool = True, randomize_appearance: bool = False):
        super().__init__(image_size)
        self.env = gym.make("CarRacing-v3", continuous=continuous,
                            domain_randomize=randomize_appearance).unwrapped
        self.action_space = self.env.action_space
        if not continuous:  # the env's 5 actions: nothing, left, right, gas, brake
            self.action_dim, self.discrete_actions = 1, 5
        self.target_speed = target_speed
        self.lookahead = lookahead
        self._tiles = np.zeros((0, 4, 2))
        self._track = np.zeros((0, 2))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, _ = self.env.reset(seed=seed)
        self._tiles = np.array(
            [t.fixtures[0].shape.vertices for t in self.env.road], dtype=np.float64
        )
        self._track = np.array([(t[2], t[3]) for t in self.env.track], dtype=np.float64)
        for _ in range(ZOOM_FRAMES):
            obs, *_ = self.env.step(0 if self.discrete_actions else np.zeros(3))
        return resize_frame(obs, self.image_size), self.info()

    def step(self, action):
        if self.discrete_actions:
            a = int(np.asarray(action).reshape(-1)[0])
        else:
            a = np.asarray(action, dtype=np.float64).reshape(3)
            a = np.clip(a, self.action_space.low, self.action_space.high)
        obs, reward, terminated, truncated, _ = self.env.step(a)
        return resize_frame(obs, self.image_size), reward, terminated, truncated, self.info()

    def state(self) -> np.ndarray:
        hull = self.env.car.hull
        v = hull.linearVelocity
        return np.array(
            [hull.position[0], hull.position[1], hull.angle, v[0], v[1], hull.angularVelocity],
            dtype=np.float32,
        )

    def is_safe(self, state: np.ndarray) -> bool:
        return bool(points_in_quads(np.asarray(state[:2], np.float64), self._tiles).any())

    def expert_action(self) -> np.ndarray:
        """Pure pursuit on the track's centreline (continuous; for discrete, the nearest of
        the env's five actions)."""
        a = self._pursuit()
        if not self.discrete_actions:
            return a
        if abs(a[0]) > 0.3:
            return np.array([1.0 if a[0] < 0 else 2.0], np.float32)
        return np.array([3.0 if a[1] > 0 else (4.0 if a[2] > 0 else 0.0)], np.float32)

    def _pursuit(self) -> np.ndarray:
        x, y, angle, vx, vy, _ = self.state()
        pos = np.array([x, y])
        nearest = int(np.argmin(((self._track - pos) ** 2).sum(1)))
        target = self._track[(nearest + self.lookahead) % len(self._track)]
        d = target - pos
        forward = np.array([-np.sin(angle), np.cos(angle)])
        right = np.array([np.cos(angle), np.sin(angle)])
        err = float(np.arctan2(d @ right, d @ forward))
        speed = float(np.hypot(vx, vy))
        target_speed = self.target_speed * (1.0 - 0.5 * min(abs(err), 1.0))
        gas = 0.3 if speed < target_speed else 0.0
        brake = 0.2 if speed > target_speed * 1.3 else 0.0
        return np.array([np.clip(2.5 * err, -1, 1), gas, brake], dtype=np.float32)

    def close(self) -> None:
        self.env.close()
