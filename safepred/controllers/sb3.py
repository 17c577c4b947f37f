"""stable-baselines3 policies as image controllers, and a DQN-from-pixels trainer.

Run ``python -m safepred.controllers.sb3 --system cartpole --steps 100000 --out dqn.zip``
to train the paper's DQN controller (slow on a CPU: CarRacing steps at ~50-80/s).
"""

from __future__ import annotations

from collections import deque
from pathlib import Path

import gymnasium as gym
import numpy as np

from safepred.controllers.base import Controller
from safepred.errors import ConfigError
from safepred.systems import make_system
from safepred.systems.base import System, resize_frame


class PixelEnv(gym.Wrapper):
    """The observation preprocessing a safepred SB3 controller is trained and run with:
    frames resized to ``size`` and the last ``frames`` stacked on the channel axis
    (channel-last uint8, which SB3's CnnPolicy transposes itself)."""

    def __init__(self, system: System, size: int = 64, frames: int = 2) -> None:
        super().__init__(system)
        self.size, self.frames = size, frames
        self.history: deque[np.ndarray] = deque(maxlen=frames)
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 3 * frames), np.uint8)
        if system.discrete_actions:
            self.action_space = gym.spaces.Discrete(system.discrete_actions)

    def observe(self, frame: np.ndarray) -> np.ndarray:
        self.history.append(resize_frame(frame, self.size))
        while len(self.history) < self.frames:
            self.history.appendleft(self.history[0])
        return np.concatenate(list(self.history), axis=-1)

    def reset(self, **kwargs):
        self.history.clear()
        frame, info = self.env.reset(**kwargs)
        return self.observe(frame), info

    def step(self, action):
        frame, reward, term, trunc, info = self.env.step(action)
        return self.observe(frame), reward, term, trunc, info


class SB3Controller(Controller):
    """A saved SB3 policy (DQN, PPO, ...) acting on frames through ``PixelEnv``'s preprocessing.

    Args:
        path: the ``.zip`` saved by SB3.
        algo: ``dqn``, ``ppo``, ``a2c``, ``sac`` ... (the SB3 class name, lower case).
        size, frames: the preprocessing it was trained with (stored beside the zip by
            ``train_dqn``; given here they must match the policy's observation space).
    """

    def __init__(self, path: str | Path, algo: str = "dqn", size: int = 64, frames: int = 2,
                 deterministic: bool = True) -> None:
        import stable_baselines3

        classes = {n.lower(): getattr(stable_baselines3, n) for n in stable_baselines3.__all__
                   if isinstance(getattr(stable_baselines3, n), type)}
        if algo.lower() not in classes:
            raise ConfigError(f"unknown SB3 algorithm {algo!r}; choose one of {sorted(classes)}")
        if not Path(path).is_file():
            raise ConfigError(f"SB3 policy {path} does not exist")
        self.model = classes[algo.lower()].load(str(path), device="cpu")
        expected = (size, size, 3 * frames)
        shape = tuple(self.model.observation_space.shape)
        # SB3 stores image spaces channel-first after its VecTransposeImage wrapper
        if shape not in (expected, (3 * frames, size, size)):
            raise ConfigError(
                f"SB3 policy {path} expects observations {shape}, "
                f"but size={size}, frames={frames} give {expected}"
            )
        self.size, self.frames, self.deterministic = size, frames, deterministic
        self.history: deque[np.ndarray] = deque(maxlen=frames)
        self.name = f"sb3-{algo}"

    def reset(self, seed: int | None = None) -> None:
        self.history.clear()

    def act(self, frame: np.ndarray) -> np.ndarray:
        self.history.append(resize_frame(frame, self.size))
        while len(self.history) < self.frames:
            self.history.appendleft(self.history[0])
        obs = np.concatenate(list(self.history), axis=-1)
        action, _ = self.model.predict(obs, deterministic=self.deterministic)
        return np.asarray(action, dtype=np.float32).reshape(-1)


def train_dqn(system: str, steps: int, out: str | Path, size: int = 64, frames: int = 2,
              seed: int = 0, buffer_size: int = 50_000, max_steps: int = 500) -> Path:
    """Train an SB3 DQN with CnnPolicy from pixels (CarRacing uses its 5 discrete actions)."""
    from stable_baselines3 import DQN
    from stable_baselines3.common.logger import Logger

    kwargs = {"continuous": False} if system == "carracing" else {}
    env = make_system(system, image_size=size, **kwargs)
    wrapped = gym.wrappers.TimeLimit(PixelEnv(env, size, frames), max_episode_steps=max_steps)
    model = DQN("CnnPolicy", wrapped, buffer_size=buffer_size, learning_starts=min(1000, steps),
                seed=seed, verbose=0, device="cpu")
    # a logger that writes nothing: SB3's default makes a /tmp/SB3-<time> folder per run
    model.set_logger(Logger(folder=None, output_formats=[]))
    model.learn(total_timesteps=steps, progress_bar=False)
    out = Path(out)
    model.save(str(out))
    return out


def parser():
    """``python -m safepred.controllers.sb3``'s parser."""
    from typing import Literal

    from safepred.cli import make_parser

    p = make_parser("python -m safepred.controllers.sb3", __doc__)
    p.add_argument("--system", type=Literal["cartpole", "carracing"], required=True,
                   help="a system with discrete actions (DQN)")
    p.add_argument("--steps", type=int, default=100_000, help="training steps")
    p.add_argument("--out", type=str, required=True, help="where to save the SB3 zip")
    p.add_argument("--size", type=int, default=64, help="image size")
    p.add_argument("--frames", type=int, default=2, help="stacked frames")
    p.add_argument("--seed", type=int, default=0)
    return p


def _main(argv: list[str] | None) -> None:
    from safepred.cli import parse

    args = parse(parser(), argv)
    path = train_dqn(args.system, args.steps, args.out, args.size, args.frames, args.seed)
    print(f"saved {path}")


def main(argv: list[str] | None = None) -> int:
    import sys

    from safepred.errors import run_main

    return run_main(_main, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    raise SystemExit(main())
