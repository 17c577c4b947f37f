"""Collection speed, measured side by side in one run (absolute times are noisy here).

Prints for CartPole and CarRacing: raw gymnasium step+render frames/s vs
``safepred.collect`` frames/s with the same (random) actions and episode lengths
(target ratio >= 0.85), the ``num_envs=2`` speed-up for CarRacing (target >= 1.5x on
2 cores), and the built-in Donkey simulator's frames/s.

    python benchmarks/collect.py [--episodes 6] [--steps 300]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

from safepred.cli import build  # noqa: E402
from safepred.collection import CollectConfig, collect  # noqa: E402
from safepred.systems.base import resize_frame  # noqa: E402
from safepred.systems.carracing import ZOOM_FRAMES  # noqa: E402
from safepred.systems.donkey.sim import DonkeySim  # noqa: E402


def raw_fps(system: str, episodes: int, steps: int) -> float:
    """Plain gymnasium: reset, step, render, resize; no safepred code in the loop."""
    if system == "cartpole":
        env = gym.make("CartPole-v1", render_mode="rgb_array").unwrapped
        env.theta_threshold_radians = np.radians(48)
    else:
        env = gym.make("CarRacing-v3").unwrapped
    rng = np.random.default_rng(0)
    frames = 0
    start = time.perf_counter()
    for ep in range(episodes):
        env.reset(seed=ep)
        if system == "carracing":
            for _ in range(ZOOM_FRAMES):
                env.step(np.zeros(3))
        for _ in range(steps):
            if system == "cartpole":
                _, _, term, trunc, _ = env.step(int(rng.integers(2)))
                obs = env.render()[120:330]
            else:
                obs, _, term, trunc, _ = env.step(rng.uniform([-1, 0, 0], [1, 1, 1]))
            resize_frame(obs, 64)
            frames += 1
            if term or trunc:
                break
    return frames / (time.perf_counter() - start)


def collect_fps(system: str, episodes: int, steps: int, num_envs: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = build(CollectConfig, {
            "system": system, "root": tmp, "episodes": episodes, "max_steps": steps,
            "num_envs": num_envs, "progress": False, "controllers": [{"kind": "random"}],
        }, "collect")
        start = time.perf_counter()
        store = collect(cfg)
        elapsed = time.perf_counter() - start
        frames = sum(len(store.load(n)) for n in store.names())
    return frames / elapsed


def donkey_fps(steps: int = 3000) -> tuple[float, float]:
    env = DonkeySim()
    env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(steps):
        env.camera_frame()
    render = steps / (time.perf_counter() - start)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, term, _, _ = env.step(env.expert_action())
        if term:
            env.reset(seed=1)
    return render, steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args()
    print(f"{'system':10} {'raw fps':>9} {'collect fps':>12} {'ratio':>6}")
    for system in ("cartpole", "carracing"):
        raw = raw_fps(system, args.episodes, args.steps)
        ours = collect_fps(system, args.episodes, args.steps, 1)
        print(f"{system:10} {raw:9.0f} {ours:12.0f} {ours / raw:6.2f}")
    one = collect_fps("carracing", 2 * args.episodes, args.steps, 1)
    two = collect_fps("carracing", 2 * args.episodes, args.steps, 2)
    print(f"carracing collect num_envs=1: {one:.0f} fps, num_envs=2: {two:.0f} fps, "
          f"speed-up {two / one:.2f}x")
    render, step = donkey_fps()
    print(f"donkey sim: render 160x120 {render:.0f} fps, step+render+resize {step:.0f} fps")


if __name__ == "__main__":
    main()
