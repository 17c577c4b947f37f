"""Conformal bounds on synthetic data with known chances: coverage bin by bin, and how wide
the valid bound is against the oracle (the smallest per-bin bound with exactly 1 - alpha
coverage of fresh data).

``python benchmarks/conformal_synthetic.py [--repeats 40] [--rare_repeats 200]``

1. Independent windows, p ~ U(0, 1), the predictor off by +0.02, Q = 10 bins of 300 to
   6,000 windows: per-bin coverage of fresh test data of the val split's size, mean valid
   bound, mean oracle bound, and the floor of any bound valid over the draw of val (the
   oracle's bound for a method that knows everything but the bin's bias, which it can
   only read off its val bin: the test statistic shifted by val's error in the bias), with
   the valid bound's ratio to each.
2. Correlated episodes (an episode's chance drifts along it, the predictor has an
   episode-level error), 30 and 300 val episodes, Q chosen on a cal draw (as the fit does
   with ``conformal.q: null``) and Q = 10: mean per-bin coverage of fresh episodes (over
   draws, and the lowest draw), mean valid bound.

3. A rare outcome from few episodes: the lowest bin holds near-certain failures whose
   few safe outcomes come from 4, 2, 1 or 0.5 % of the episodes (those recover: a third of
   their windows there are safe, a rate the predictor gets right on average), 250 val
   episodes as the Donkey default had, Q = 5, bins as fitted (``conformal.min_episodes``
   0), merged until each holds 3 episodes of its rarer outcome (the default) and 10: the
   lowest bin's coverage of fresh val-sized test sets (with its standard error over
   draws), the mean bound there.

Every number is over ``--repeats`` independent draws of val and test (``--rare_repeats``
in part 3: there one draw's coverage is nearly 0 or 1, so 40 draws leave the mean
uncertain by 0.02-0.03, as wide as the question).
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from safepred.calibration.conformal import concali, empirical_coverage

ALPHA = 0.05


def iid(n: int, rng, bias: float = 0.02, chances: bool = False):
    p = rng.uniform(0, 1, n)
    g, y = np.clip(p + bias, 0, 1), (rng.random(n) < p).astype(float)
    return (g, y, p) if chances else (g, y)


def episodes(n_eps: int, rng, length: int = 150):
    """Chance per episode drifts along it; the predictor sees it with an episode-level
    error; outcomes are correlated within an episode through the shared chance."""
    start = rng.uniform(0.05, 0.95, n_eps)
    drift = rng.normal(0, 0.1, n_eps)
    t = np.linspace(0, 1, length)
    p = np.clip(start[:, None] + drift[:, None] * t[None], 0.01, 0.99).ravel()
    error = np.repeat(rng.normal(0, 0.05, n_eps), length)
    g = np.clip(p + error + rng.normal(0, 0.02, len(p)), 0, 1)
    return g, (rng.random(len(p)) < p).astype(float), np.repeat(np.arange(n_eps), length)


def oracle_bounds(edges: np.ndarray, bin_size: int, rng, draws: int = 200,
                  m: int = 200, n: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """Per bin of ``edges``: the 1 - alpha quantile of the coverage statistic over fresh
    test sets (the oracle: the bound that covers exactly 1 - alpha of them), and the same
    quantile with each test set's statistic shifted by an independent val bin's error in
    the bin's bias (the floor of a bound that must hold over the draw of val too)."""
    q = len(edges) - 1
    oracle, floor = np.empty(q), np.empty(q)
    for j in range(q):
        deltas, shifted = [], []
        for _ in range(draws // 10):
            g, y, p = iid(bin_size * q * 3, rng, chances=True)
            inside = np.flatnonzero((g >= edges[j]) & (g < edges[j + 1]))
            sel, val = inside[:bin_size], inside[bin_size:2 * bin_size]
            bias = float(np.mean(g[inside] - p[inside]))  # the bin's expected gap
            error = g[val].mean() - y[val].mean() - bias
            pick = rng.integers(0, len(sel), (m, n))
            gap = g[sel][pick].mean(1) - y[sel][pick].mean(1)
            deltas.append(np.abs(gap))
            shifted.append(np.abs(gap + error))
        oracle[j] = np.quantile(np.concatenate(deltas), 1 - ALPHA)
        floor[j] = np.quantile(np.concatenate(shifted), 1 - ALPHA)
    return oracle, floor


def part_iid(repeats: int) -> None:
    print("| bin size | per-bin coverage (mean / lowest bin) | valid mean bound | oracle | ratio "
          "| floor (valid over val's draw) | ratio to the floor |")
    print("|---|---|---|---|---|---|---|")
    for size in (300, 600, 2000, 6000):
        covs, widths = [], []
        edges = None
        for r in range(repeats):
            rng = np.random.default_rng(10_000 * size + r)
            gv, yv = iid(size * 10, rng)
            gt, yt = iid(size * 10, rng)
            b = concali(gv, yv, ALPHA, 10, 200, 1000, "valid", r)
            covs.append(empirical_coverage(b, gt, yt, r)["per_bin"])
            widths.append(b.bounds)
            edges = b.edges if edges is None else edges
        per_bin = np.nanmean(np.array(covs), 0)
        oracle, floor = oracle_bounds(edges, size, np.random.default_rng(size))
        valid = float(np.mean(widths))
        print(f"| {size} | {per_bin.mean():.3f} / {per_bin.min():.3f} | {valid:.4f} | "
              f"{oracle.mean():.4f} | {valid / oracle.mean():.2f} | {floor.mean():.4f} | "
              f"{valid / floor.mean():.2f} |")


def part_episodes(repeats: int) -> None:
    from safepred.calibration.postprocess import Conformal, ConformalConfig

    print("\n| val episodes | Q | mean per-bin coverage (mean over draws / lowest draw) "
          "| valid mean bound |")
    print("|---|---|---|---|")
    for n_eps in (30, 300):
        for rule in ("chosen on cal", 10):
            covs, widths, qs = [], [], []
            for r in range(repeats):
                rng = np.random.default_rng(1_000 * n_eps + r)
                gc, yc, ec = episodes(n_eps, rng)  # cal: where the fit chooses Q
                gv, yv, ev = episodes(n_eps, rng)
                gt, yt, _ = episodes(n_eps, rng)
                q = rule if isinstance(rule, int) else Conformal(ConformalConfig(
                    m=100, n=500)).choose_bins(gc[:, None], yc[:, None], ec)[0]
                qs.append(q)
                b = concali(gv, yv, ALPHA, q, 200, 1000, "valid", r, ev)
                covs.append(np.nanmean(empirical_coverage(b, gt, yt, r)["per_bin"]))
                widths.append(b.mean_bound)
            tol = 2 * math.sqrt(ALPHA * (1 - ALPHA) / repeats)
            label = f"{rule} (median {int(np.median(qs))})" if not isinstance(rule, int) \
                else str(rule)
            print(f"| {n_eps} | {label} | {np.mean(covs):.3f} / {np.min(covs):.3f} of "
                  f"{repeats} draws (tolerance {tol:.3f}) | {np.mean(widths):.4f} |")


def rare_episodes(n_eps: int, rng, length: int = 60, recover: float = 0.04):
    """Episodes whose first half lies in a near-certain failure (P(safe) about 0.013: a
    share ``recover`` of the episodes is safe in a third of those windows, the others in
    none) and whose second half spreads over the rest of the range."""
    half = length // 2
    rare = rng.random(n_eps) < recover
    low_p = np.where(rare, 1 / 3, 0.0)[:, None].repeat(half, 1)
    rate = recover / 3
    low_g = np.clip(rate + rng.normal(0, 0.002, (n_eps, half)), 0, 0.03)
    hi_p = rng.uniform(0.1, 0.95, n_eps)[:, None].repeat(half, 1)
    hi_g = np.clip(hi_p + rng.normal(0, 0.03, (n_eps, half)), 0.05, 1)
    p = np.concatenate([low_p, hi_p], 1).ravel()
    g = np.concatenate([low_g, hi_g], 1).ravel()
    return g, (rng.random(len(p)) < p).astype(float), np.repeat(np.arange(n_eps), length)


def part_rare(repeats: int) -> None:
    print("\n| episodes showing the safe outcome | min_episodes | bins | lowest bin: "
          "coverage of fresh val-sized test sets (standard error) | its mean bound |")
    print("|---|---|---|---|---|")
    for recover in (0.04, 0.02, 0.01, 0.005):
        for min_episodes in (0, 3, 10):
            covs, widths, bins = [], [], []
            for r in range(repeats):
                rng = np.random.default_rng(77_000 + r)
                gv, yv, ev = rare_episodes(250, rng, recover=recover)
                gt, yt, _ = rare_episodes(250, rng, recover=recover)
                b = concali(gv, yv, ALPHA, 5, 200, 1000, "valid", r, ev, min_episodes)
                covs.append(empirical_coverage(b, gt, yt, r)["per_bin"][0])
                widths.append(b.bounds[0])
                bins.append(len(b.bounds))
            se = np.nanstd(covs) / math.sqrt(np.isfinite(covs).sum())
            print(f"| {recover:.1%} | {min_episodes} | {np.median(bins):.0f} | "
                  f"{np.nanmean(covs):.3f} ({se:.3f}) over {repeats} draws | "
                  f"{np.mean(widths):.4f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=40)
    ap.add_argument("--rare_repeats", type=int, default=200)
    ap.add_argument("--parts", type=int, nargs="+", default=[1, 2, 3], choices=[1, 2, 3])
    args = ap.parse_args()
    if 1 in args.parts:
        part_iid(args.repeats)
    if 2 in args.parts:
        part_episodes(args.repeats)
    if 3 in args.parts:
        part_rare(args.rare_repeats)


if __name__ == "__main__":
    main()
