"""CartPole from pixels: safe iff |theta| <= 6 degrees; the episode runs on to 48 degrees."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from safepred.systems.base import System, resize_frame

SAFE_ANGLE_DEG = 6.0
TERMINAL_ANGLE_DEG = 48.0


class CartPole(System):
    """gymnasium ``CartPole-v1`` rendered to frames, with its termination widened to 48 degrees.

    Args:
        image_size: side of the square observation.
        crop: rows of the 600x400 render kept (the band where cart and pole move).
        randomize_appearance: per episode, shift the lighting (a random gain per colour
            channel and brightness) and invert the background with probability 1/2: the
            out-of-distribution frames of the shift evaluation. Dynamics are unchanged.
    """

    name = "cartpole"
    randomizes = True
    state_names = ("x", "x_dot", "theta", "theta_dot")
    action_dim = 1
    discrete_actions = 2
    # past 48 degrees is a failure; the cart leaving the track (|x| > 2.4) also terminates,
    # and fails only if the pole is past 6 degrees then
    termination_implies_failure = False

    #: gymnasium's frame rate for the env: one step per frame
    metadata = {"render_fps": 50}

    def __init__(self, image_size: int = 64, crop: tuple[int, int] = (120, 330),
                 randomize_appearance: bool = False) -> None:
        super().__init__(image_size)
        self.randomize_appearance = randomize_appearance
        self._gain = np.ones(3, np.float32)
        self._invert = False
        self.env = gym.make("CartPole-v1", render_mode="rgb_array").unwrapped
        self.env.theta_threshold_radians = math.radians(TERMINAL_ANGLE_DEG)
        self.action_space = gym.spaces.Discrete(2)
        self.crop = crop
        self.camera_aspect = 600 / (crop[1] - crop[0])  # the band of the 600-wide render

    @staticmethod
    def _appearance(seed: int | None) -> tuple[np.ndarray, bool]:
        """The lighting (a gain per colour channel) and background inversion of a seed."""
        rng = np.random.default_rng(seed)
        gain = (rng.uniform(0.5, 1.0) * rng.uniform(0.6, 1.2, 3)).astype(np.float32)
        return gain, bool(rng.random() < 0.5)

    @staticmethod
    def _lit(frames: np.ndarray, gain: np.ndarray, invert: bool) -> np.ndarray:
        x = frames.astype(np.float32)
        if invert:
            x = 255.0 - x
        return np.clip(x * gain, 0, 255).astype(np.uint8)

    def _frame(self) -> np.ndarray:
        frame = resize_frame(self.env.render()[self.crop[0] : self.crop[1]], self.image_size)
        if not self.randomize_appearance:
            return frame
        return self._lit(frame, self._gain, self._invert)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.env.reset(seed=seed)
        if self.randomize_appearance:
            self._gain, self._invert = self._appearance(seed)
        return self._frame(), self.info()

    def appearance_views(self, frames: np.ndarray, states: np.ndarray,
                         state_names: list[str], appearance: int,
                         steps: np.ndarray) -> np.ndarray:
        """The recorded frames at ``steps`` under ``appearance``'s lighting: the
        randomized appearance is a map of the frame's pixels, so no state is needed."""
        return self._lit(frames[steps], *self._appearance(int(appearance)))

    def step(self, action):
        _, reward, terminated, truncated, _ = self.env.step(int(np.asarray(action).reshape(-1)[0]))
        return self._frame(), reward, terminated, truncated, self.info()

    def state(self) -> np.ndarray:
        return np.asarray(self.env.state, dtype=np.float32)

    def is_safe(self, state: np.ndarray) -> bool:
        return abs(float(state[2])) <= math.radians(SAFE_ANGLE_DEG)

    def expert_action(self) -> np.ndarray:
        x, x_dot, theta, theta_dot = self.state()
        # A PD law on the pole angle with a weak pull of the cart back to the centre.
        u = 12.0 * theta + 2.5 * theta_dot + 0.3 * x + 0.8 * x_dot
        return np.array([1.0 if u > 0 else 0.0], dtype=np.float32)

    def close(self) -> None:
        self.env.close()
