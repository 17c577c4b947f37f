"""What the camera mount's check costs per step: ``step`` with ``monitor.mount: adapt`` on a
moved view (each frame's move undone, the running mean re-aligned every few frames)
against ``step`` with the check off, interleaved in one run over the same frames, for the
torch monitor and the ONNX runtime, on one thread.

    python benchmarks/mount_step.py --model_uri models:/safepred-donkey@champion \\
        --store data/donkey-shift-seed9/store-<key>
    python benchmarks/mount_step.py      # Donkey's shapes, untrained weights (speed only)
"""

from __future__ import annotations

import argparse
import copy
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from monitor import stepped  # noqa: E402

from safepred.adaptation.corruptions import corrupt  # noqa: E402
from safepred.adaptation.mount import Mount  # noqa: E402
from safepred.export import export  # noqa: E402
from safepred.runtime import OnnxMonitor  # noqa: E402


def interleaved(off, on, frames: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per-step seconds of monitors ``off`` and ``on`` stepping the same frames in turn,
    and how many of ``on``'s answers had the move undone."""
    a, b, undone = [], [], 0
    for frame, action in zip(frames, actions, strict=True):
        t0 = time.perf_counter()
        off.step(frame, action)
        t1 = time.perf_counter()
        out = on.step(frame, action)
        t2 = time.perf_counter()
        a.append(t1 - t0)
        b.append(t2 - t1)
        undone += int(bool(out.get("mount_moved", False)) and not out["reason"])
    return np.array(a), np.array(b), undone


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model_uri", default=None, help="a registered model with a fitted "
                        "mount (default: Donkey's shapes, untrained weights)")
    parser.add_argument("--store", default=None, help="an episode store whose drives are "
                        "stepped through (default: random frames)")
    parser.add_argument("--steps", type=int, default=3000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    mon, what, drives, source = stepped(args.model_uri, args.store)
    frames = np.concatenate([f for f, _ in drives])[:args.steps]
    actions = np.concatenate([a for _, a in drives])[:args.steps]
    source = f"{len(frames)} frames of {source}"
    if mon.postprocessor.mount is None:  # speed only: a mount that undoes every move
        mount = Mount()
        mount.reference = frames[:200].mean((0, -1)) / 255.0
        mount.thresholds = np.zeros((mount.stages, 3))
        mon.postprocessor.mount = mount
    moved = corrupt(frames, "roll", 1)
    with tempfile.TemporaryDirectory() as tmp:
        bundle = export(mon, Path(tmp) / "bundle")
        rows = []
        pairs = (("SafetyMonitor (torch)", lambda: copy.deepcopy(mon)),
                 ("OnnxMonitor (onnxruntime)", lambda: OnnxMonitor.load(bundle)))
        for name, make in pairs:
            off, on = make(), make()
            off.configure(mount="off")
            on.configure(mount="adapt")
            a, b, undone = interleaved(off, on, moved, actions)
            rows.append((name, a, b, undone))
    print(f"{what}: {mon.image_size}px frames, window {mon.window}; one thread, {source} "
          f"rolled by 5 deg, interleaved")
    print("| monitor | mount off: mean (ms) | mount adapt: mean (ms) | adapt p99 (ms) | "
          "ratio | steps with the move undone |")
    print("|---|---|---|---|---|---|")
    for name, a, b, undone in rows:
        print(f"| {name} | {a.mean() * 1e3:.2f} | {b.mean() * 1e3:.2f} | "
              f"{np.quantile(b, 0.99) * 1e3:.2f} | {b.mean() / a.mean():.2f}x | "
              f"{undone} of {len(b)} |")


if __name__ == "__main__":
    main()
