"""The monitor in the robot's loop: per-frame cost of ``SafetyMonitor.step`` against its
limit (one encoder pass for the new frame plus the head over the window) and against
re-predicting the whole window each frame.

Side by side in one run, one torch thread, Donkey's shapes (64x64 frames, VAE with
32 latents, the default config's Transformer head, three horizons) with calibrators
(lookup tables), conformal bounds and the shift score as the fit registers them;
untrained weights (speed only); windows m = 4 and m = 32. The last column is the limit
ratio: the window's frames encoded in one batch (plus the head) against one frame (plus
the head), what a per-frame monitor at its limit saves over re-predicting at its limit
(re-predicting also converts and checks the whole window, so the measured ratio can lie
a little above it).

Then the cost of adapting in the loop: ``step`` with normalisation adaptation
(``adapt: always``, an extra encoder pass per frame in batches of 8), with online
intervals, recalibration and alarm thresholds, with both, with MEMO on the head (``memo:
always``, 8 views, one step), with MEMO and normalisation adaptation, and with the valid
input domain fitted (each frame's mean intensity, ``sharpness``, ``spread`` and the run
of identical frames checked), each against
the plain step, interleaved in the same run (m = 4). The target is at most 2x.

    python benchmarks/monitor.py
"""

from __future__ import annotations

import time

import numpy as np
import torch

from safepred.adaptation.domain import sharpness, spread, still_runs
from safepred.adaptation.shift import LatentShift
from safepred.calibration.calibrators import select_calibrator
from safepred.calibration.conformal import concali
from safepred.calibration.postprocess import PostProcessor
from safepred.models import MonolithicSequence
from safepred.monitor import SafetyMonitor


def _monitor(m: int, size: int = 64) -> tuple[SafetyMonitor, np.ndarray, np.ndarray]:
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    pred = MonolithicSequence(3, size, 2, kind="transformer", latent_dim=32, hidden=64).eval()
    p = rng.uniform(0, 1, 3000)
    y = (rng.random(3000) < p).astype(float)
    cals = [select_calibrator(p, y, ("logistic", "isotonic"), seed=0).chosen.as_table()
            for _ in range(3)]
    bounds = [concali(p, y, 0.05, 10, 50, 200, "valid", 0) for _ in range(3)]
    shift = LatentShift().fit(rng.normal(size=(500, 32)))
    mon = SafetyMonitor(pred, [30, 60, 90], m, size, 2,
                        PostProcessor.of(cals, bounds, shift=shift))
    return mon, rng.integers(0, 256, (2000, size, size, 3), dtype=np.uint8), \
        rng.normal(size=(2000, 2)).astype(np.float32)


def stepped(model_uri: str | None, store: str | None
            ) -> tuple[SafetyMonitor, str, list[tuple[np.ndarray, np.ndarray]], str]:
    """What a step benchmark steps: the monitor (a registered model, or Donkey's shapes
    with untrained weights) and the drives, (frames, actions) pairs (those of an episode
    store, or random frames in drives of 200), each with its words for the printout."""
    if model_uri:
        import safepred

        mon, what = safepred.load(model_uri), model_uri
        rng = np.random.default_rng(0)
        s = mon.image_size
        frames = rng.integers(0, 256, (2000, s, s, 3), dtype=np.uint8)
        actions = rng.normal(size=(2000, mon.action_dim)).astype(np.float32)
    else:
        mon, frames, actions = _monitor(4)
        what = "Donkey's shapes, untrained weights"
    if store:
        from safepred.data.store import EpisodeStore

        opened = EpisodeStore.open(store)
        drives = [(np.asarray(e.images), np.asarray(e.actions))
                  for e in (opened.load(name) for name in opened.names())]
        return mon, what, drives, f"{len(drives)} drives of {store}"
    drives = [(frames[i:i + 200], actions[i:i + 200]) for i in range(0, len(frames), 200)]
    return mon, what, drives, "random frames"


def bench(m: int, n: int = 400) -> dict[str, float]:
    mon, frames, actions = _monitor(m)
    pred = mon.predictor
    x = torch.from_numpy(frames[:1]).float().div_(255).permute(0, 3, 1, 2)
    xm = torch.from_numpy(frames[:m]).float().div_(255).permute(0, 3, 1, 2)
    z, a = torch.randn(1, m, 32), torch.randn(1, m, 2)
    win, wa = frames[None, :m], actions[None, :m]
    step, enc, enc_m, head, window = (np.empty(n) for _ in range(5))
    with torch.no_grad():
        for t in range(m):  # fill the window
            mon.step(frames[t], actions[t])
        # interleaved, so that every measurement sees the same load on a noisy machine
        for i in range(n):
            start = time.perf_counter()
            mon.step(frames[m + i], actions[m + i])
            step[i] = time.perf_counter() - start
            start = time.perf_counter()
            pred.encoder.encode(x)
            enc[i] = time.perf_counter() - start
            start = time.perf_counter()
            pred.encoder.encode(xm)
            enc_m[i] = time.perf_counter() - start
            start = time.perf_counter()
            pred.forward_latents(z, a)
            head[i] = time.perf_counter() - start
            start = time.perf_counter()
            mon.predict(win, wa)
            window[i] = time.perf_counter() - start
    step, enc, enc_m, head, window = (v * 1e3 for v in (step, enc, enc_m, head, window))
    limit = np.median(enc) + np.median(head)
    limit_ratio = (np.median(enc_m) + np.median(head)) / limit
    return {"m": m, "step_p50": np.median(step), "step_p99": np.quantile(step, 0.99),
            "encoder": np.median(enc), "head": np.median(head), "limit": limit,
            "window": np.median(window), "step_over_limit": np.median(step) / limit,
            "speedup_vs_window": np.median(window) / np.median(step),
            "encoder_m": np.median(enc_m), "limit_ratio": limit_ratio}


def adaptation_cost(n: int = 400, m: int = 4) -> dict[str, float]:
    """Mean step time of each adaptation setting over the plain step's."""
    from safepred.calibration.online import OnlineConfig

    setups = {"plain": {}, "adapt": {"adapt": "always"},
              "online+recalibrate": {"online": True}, "both": {"adapt": "always",
                                                               "online": True},
              "memo": {"memo": "always"}, "memo+adapt": {"memo": "always", "adapt": "always"},
              "domain": {"domain": True}}
    monitors = {}
    for name, how in setups.items():
        mon, frames, actions = _monitor(m)
        mon.set_adaptation(how.get("adapt", "off"))
        mon.set_memo(how.get("memo", "off"))
        if how.get("online"):
            mon.enable_online(OnlineConfig(enabled=True, recalibrate=True, alarm=True))
        if how.get("domain"):  # fitted on the frames themselves: every step is inside
            gray = frames.mean(-1) / 255
            mon.postprocessor.fit_domain(actions, gray.mean((1, 2)),
                                         sharpnesses=sharpness(gray), spreads=spread(gray),
                                         still=int(still_runs(frames).max()))
        monitors[name] = mon
    times = {name: np.empty(n) for name in setups}
    with torch.no_grad():
        for t in range(m + 100):  # fill the windows and the pending predictions
            for mon in monitors.values():
                mon.step(frames[t], actions[t], safe=bool(t % 3))
        for i in range(n):
            t = m + 100 + i
            for name, mon in monitors.items():
                start = time.perf_counter()
                mon.step(frames[t], actions[t], safe=bool(t % 3))
                times[name][i] = time.perf_counter() - start
    # the mean, not the median: adaptation pays for a batch of 8 frames every 8th step
    plain = np.mean(times["plain"])
    return {name: np.mean(v) / plain for name, v in times.items()} | {"plain_ms": plain * 1e3}


def main() -> None:
    torch.set_num_threads(1)
    print("| m | step p50 (ms) | step p99 | encoder pass | head | limit (enc + head) | "
          "re-predict window | step / limit | re-predict / step | m frames in one batch | "
          "limit ratio (m frames + head) / (1 frame + head) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for m in (4, 32):
        r = bench(m)
        print(f"| {r['m']} | {r['step_p50']:.2f} | {r['step_p99']:.2f} | {r['encoder']:.2f} | "
              f"{r['head']:.2f} | {r['limit']:.2f} | {r['window']:.2f} | "
              f"{r['step_over_limit']:.2f}x | {r['speedup_vs_window']:.1f}x | "
              f"{r['encoder_m']:.2f} | {r['limit_ratio']:.1f}x |")
    c = adaptation_cost()
    print(f"\nmean step with adaptation / plain step (plain {c['plain_ms']:.2f} ms, m = 4):")
    print("| normalisation adaptation | online intervals + recalibration + alarm | both | MEMO | "
          "MEMO + normalisation | valid input domain (intensity, sharpness, spread, frozen) |")
    print("|---|---|---|---|---|---|")
    print(f"| {c['adapt']:.2f}x | {c['online+recalibrate']:.2f}x | {c['both']:.2f}x | "
          f"{c['memo']:.2f}x | {c['memo+adapt']:.2f}x | {c['domain']:.2f}x |")


if __name__ == "__main__":
    main()
