"""Calibration and conformal speed, on synthetic scores (one run, this machine).

* all seven netcal calibrators selected on 20,000 cal samples (3 episode folds + refit;
  ENIR on a 4,000-sample subsample), target < 10 s;
* ConCali, both methods (valid also with episode groups), Q = 10, M = 1000, N = 1000 on
  60,000 val samples, target well under a second.

    python benchmarks/calibration.py
"""

from __future__ import annotations

import time

import numpy as np

from safepred.calibration.calibrators import select_calibrator
from safepred.calibration.conformal import concali


def main() -> None:
    rng = np.random.default_rng(0)
    n = 20_000
    p = rng.uniform(0, 1, n)
    y = (rng.random(n) < p).astype(int)
    raw = np.clip(p**3, 1e-4, 1 - 1e-4)
    groups = np.repeat(np.arange(100), n // 100)
    select_calibrator(raw[:500], y[:500], names=("temperature",))  # imports, first-call cost
    start = time.perf_counter()
    sel = select_calibrator(raw, y, groups=groups)
    print(f"select 7 calibrators on {n} samples: {time.perf_counter() - start:.1f} s "
          f"(chose {sel.chosen.name})")
    g = rng.uniform(0, 1, 60_000)
    phi = (rng.random(60_000) < g).astype(float)
    episodes = np.repeat(np.arange(300), 200)  # 300 episodes of 200 windows
    for method, grp in (("paper", None), ("valid", None), ("valid", episodes)):
        start = time.perf_counter()
        concali(g, phi, q=10, m=1000, n=1000, method=method, groups=grp)
        label = method if grp is None else f"{method} with 300 episodes"
        print(f"ConCali {label}, Q=10 M=1000 N=1000: {time.perf_counter() - start:.3f} s")


if __name__ == "__main__":
    main()
