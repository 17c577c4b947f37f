"""Scoring whole episodes: each frame encoded once, the head over windows of latents.

Side by side in one run, on the default Donkey predictor's shapes (64x64 frames, VAE with
32 latents, LSTM head, window m = 4, three horizons), untrained weights (speed only):

* the raw encoder alone over every frame (the floor: one encoder pass per frame),
* ``SafetyMonitor.predict_episode`` (what ``safepred.predict`` and the fit's cal / val /
  test scoring do: encode once, head over windows of cached latents), target >= 0.9x the
  raw encoder's frames per second,
* ``SafetyMonitor.predict`` over every window (each frame encoded m times: before).

    python benchmarks/scoring.py
"""

from __future__ import annotations

import time

import numpy as np
import torch

from safepred.models import MonolithicSequence
from safepred.monitor import SafetyMonitor


def _best(fn, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    torch.manual_seed(0)
    m, size, n = 4, 64, 2000
    pred = MonolithicSequence(3, size, 2, kind="lstm", latent_dim=32, hidden=64).eval()
    mon = SafetyMonitor(pred, [30, 60, 90], m, size, 2)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    actions = rng.normal(size=(n, 2)).astype(np.float32)
    windows = np.lib.stride_tricks.sliding_window_view(frames, m, axis=0)
    windows = np.moveaxis(windows, -1, 1)
    win_actions = np.moveaxis(np.lib.stride_tricks.sliding_window_view(actions, m, axis=0), -1, 1)

    @torch.no_grad()
    def raw_encoder():
        for i in range(0, n, 512):
            x = torch.from_numpy(frames[i:i + 512]).float().div_(255).permute(0, 3, 1, 2)
            pred.encoder.encode(x)

    def episode():
        mon.predict_episode(frames, actions, batch=512)

    def per_window():
        for i in range(0, len(windows), 512):
            mon.predict(windows[i:i + 512], win_actions[i:i + 512])

    episode()  # first-call cost
    t_raw, t_ep, t_win = _best(raw_encoder), _best(episode), _best(per_window)
    fps = {"raw encoder": n / t_raw, "predict_episode": n / t_ep, "predict per window": n / t_win}
    print(f"{n} frames of {size}x{size}, window {m}, torch threads {torch.get_num_threads()}")
    for name, v in fps.items():
        print(f"  {name:20s} {v:8.0f} frames/s")
    print(f"predict_episode / raw encoder: {fps['predict_episode'] / fps['raw encoder']:.2f}x "
          f"(target >= 0.9); per-window / raw encoder: "
          f"{fps['predict per window'] / fps['raw encoder']:.2f}x")


if __name__ == "__main__":
    main()
