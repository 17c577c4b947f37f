"""The torch-free runtime against the torch monitor, and both inside donkeycar's loop.

1. Per-step time of ``OnnxMonitor.step`` against ``SafetyMonitor.step`` on one thread,
   interleaved in one run over the same frames, and the largest |p_safe| difference
   between them (with the model's own adaptation setting).
2. Each as a donkeycar part (``SafetyPart``) in donkeycar's ``Vehicle`` loop at 20 Hz
   (``DRIVE_LOOP_HZ``'s default) beside a part that plays the frames: donkeycar's own
   profiler table (ms per loop).
3. Install size: the runtime (onnxruntime and numpy and what they need, plus safepred's
   own files) against the full install (torch, lightning, MLflow, ... : everything
   ``pip install safepred`` resolves), summed from the installed files of this
   environment's distributions.

    python benchmarks/runtime.py --model_uri models:/safepred-donkey@champion \
        --store data/donkey-replay-seed7/store-<key>   # fresh drives (replay collects them)
    python benchmarks/runtime.py            # Donkey's shapes, untrained weights (speed only)
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from monitor import stepped  # noqa: E402

from safepred.export import export  # noqa: E402
from safepred.integrations.donkeycar import SafetyPart  # noqa: E402
from safepred.runtime import OnnxMonitor  # noqa: E402


def step_times(torch_monitor, onnx_monitor, episodes, n: int) -> dict[str, float]:
    """Interleaved per-step times (ms) of both monitors over ``episodes`` ((frames,
    actions) pairs, each a new episode for both) until ``n`` steps answered, and the
    largest difference of their chances."""
    a, b = [], []
    worst, alarms_differ, alarmed = 0.0, 0, 0
    for frames, actions in episodes:
        torch_monitor.new_episode()
        onnx_monitor.new_episode()
        for frame, action in zip(frames, actions, strict=True):
            start = time.perf_counter()
            x = torch_monitor.step(frame, action)
            middle = time.perf_counter()
            y = onnx_monitor.step(frame, action)
            end = time.perf_counter()
            if x["status"] != "scored":
                continue
            a.append(middle - start)
            b.append(end - middle)
            worst = max(worst, float(np.abs(x["p_safe"] - y["p_safe"]).max()))
            alarms_differ += int((x["alarm"] != y["alarm"]).any())
            alarmed += int(x["alarm"].any())
        if len(a) >= n:
            break
    a, b = np.array(a), np.array(b)
    return {"torch_ms": np.mean(a) * 1e3, "onnx_ms": np.mean(b) * 1e3,
            "torch_p99": np.quantile(a, 0.99) * 1e3, "onnx_p99": np.quantile(b, 0.99) * 1e3,
            "ratio": np.mean(a) / np.mean(b), "worst": worst, "alarms_differ": alarms_differ,
            "steps": len(a), "alarmed": alarmed}


class _Player:
    def __init__(self, frames, actions) -> None:
        self.frames, self.actions, self.i = frames, actions, 0

    def run(self):
        i = self.i % len(self.frames)
        self.i += 1
        return self.frames[i], float(self.actions[i, 0]), float(self.actions[i, 1])


def vehicle_profile(uri: str, frames, actions, loops: int) -> str:
    """donkeycar's profiler table for the part of ``uri`` at 20 Hz."""
    import donkeycar.vehicle as vehicle

    records = []
    handler = logging.Handler()
    handler.emit = lambda record: records.append(record.getMessage())
    log = logging.getLogger("donkeycar.vehicle")
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    log.propagate = False  # the table once, here
    try:
        part = SafetyPart(uri, brake_on_alarm=True)
        V = vehicle.Vehicle()
        inputs = ["cam/image_array", "pilot/angle", "pilot/throttle"]
        V.add(_Player(frames, actions), outputs=inputs)
        V.add(part, inputs=inputs, outputs=part.outputs())
        V.start(rate_hz=20, max_loop_count=loops)
    finally:
        log.removeHandler(handler)
        log.propagate = True
    tables = [r for r in records if "+" in r and "part" in r]
    return tables[-1].strip() if tables else "(no profiler table)"


def _files_size(dist: metadata.Distribution) -> int:
    total = 0
    for f in dist.files or []:
        path = Path(dist.locate_file(f))
        if path.is_file():
            total += path.stat().st_size
    return total


def _closure(names: list[str]) -> set[str]:
    """The distributions ``names`` need, without extras, as installed here."""
    seen: set[str] = set()
    todo = list(names)
    while todo:
        name = re.split(r"[\s;<>=!~\[(]", todo.pop(), maxsplit=1)[0].lower().replace("_", "-")
        if name in seen:
            continue
        try:
            dist = metadata.distribution(name)
        except metadata.PackageNotFoundError:
            continue
        seen.add(name)
        for req in dist.requires or []:
            if "extra ==" not in req and "sys_platform == \"win32\"" not in req:
                todo.append(req)
    return seen


def install_sizes() -> tuple[float, float, int, int]:
    """(runtime MB, full MB, runtime distributions, full distributions)."""
    own = _files_size(metadata.distribution("safepred"))
    runtime = _closure(["onnxruntime", "numpy"])
    full = _closure(["safepred"])
    size = {n: _files_size(metadata.distribution(n)) for n in runtime | full}
    return ((sum(size[n] for n in runtime) + own) / 1e6, sum(size[n] for n in full) / 1e6,
            len(runtime) + 1, len(full))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model_uri", default=None, help="a registered model (default: "
                        "Donkey's shapes with untrained weights)")
    parser.add_argument("--store", default=None, help="an episode store whose drives are "
                        "stepped through (default: random frames)")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--loops", type=int, default=200)
    args = parser.parse_args()
    torch.set_num_threads(1)
    mon, what, episodes, source = stepped(args.model_uri, args.store)
    if not args.model_uri:
        mon.set_adaptation("always")
    frames = np.concatenate([f for f, _ in episodes[:3]])
    actions = np.concatenate([a for _, a in episodes[:3]])
    with tempfile.TemporaryDirectory() as tmp:
        bundle = export(mon, Path(tmp) / "bundle")
        rt = OnnxMonitor.load(bundle)
        r = step_times(mon, rt, episodes, args.steps)
        print(f"{what}: window {mon.window}, {mon.image_size}px frames, horizons "
              f"{mon.horizons}, adapt {mon.adapt}; one thread, {r['steps']} steps of {source}, "
              "interleaved")
        print("| monitor | mean step (ms) | p99 (ms) |")
        print("|---|---|---|")
        print(f"| SafetyMonitor (torch) | {r['torch_ms']:.2f} | {r['torch_p99']:.2f} |")
        print(f"| OnnxMonitor (onnxruntime) | {r['onnx_ms']:.2f} | {r['onnx_p99']:.2f} |")
        print(f"torch / onnx: {r['ratio']:.2f}x; largest |p_safe| difference {r['worst']:.1e}, "
              f"steps whose alarms differ: {r['alarms_differ']} (of {r['alarmed']} steps with an "
              "alarm at some horizon)")
        import cv2

        small = [cv2.resize(f, (160, 120)) for f in frames[:300]]
        print(f"\ndonkeycar Vehicle at 20 Hz, {args.loops} loops, 160x120 camera frames "
              "(donkeycar's profiler, ms):")
        print("bundle (OnnxMonitor):")
        print(vehicle_profile(str(bundle), small, actions, args.loops))
        if args.model_uri:
            print("registered model (SafetyMonitor):")
            print(vehicle_profile(args.model_uri, small, actions, args.loops))
    rt_mb, full_mb, n_rt, n_full = install_sizes()
    print(f"\ninstall size: runtime {rt_mb:.0f} MB ({n_rt} distributions) vs full "
          f"{full_mb:.0f} MB ({n_full}): {full_mb / rt_mb:.0f}x smaller")


if __name__ == "__main__":
    main()
