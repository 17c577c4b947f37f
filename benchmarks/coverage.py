"""Coverage audit of a fitted model on fresh episodes that no fitting ever saw.

Collects ``--episodes`` new episodes of the config's system with a new seed (the same
driving policy: the distilled controller is copied from the config's data root, and its
distillation is deterministic anyway), scores every window with the registered monitor
(each frame encoded once), labels them failure-aware, and prints per horizon the valid
bound's per-bin coverage (``empirical_coverage``: M resamples of N of the fresh windows
in each val bin), the bound, and the windows and episodes behind each bin; and the raw and
calibrated ECE and Brier score on the same fresh windows, the ECE change with its
episode-bootstrap standard error. Besides the coverage of the pooled fresh windows, each
bin's coverage of fresh test sets as large as the val split (``--test_sets`` draws of that
many fresh episodes): the size the valid bound is built to cover. The episodes are as long
as the config's evaluation episodes (those calibration and bounds were fitted on) unless
``--max_steps`` says otherwise.

    python benchmarks/coverage.py --config conf/donkey.yaml \\
        --model models:/safepred-donkey@champion --episodes 300 --seed 1
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

import safepred
from safepred.calibration.conformal import empirical_coverage
from safepred.calibration.metrics import brier_score, ece_change, episode_resamples
from safepred.collect import collect, config_from_args, share_controller
from safepred.data.windows import future_labels


def _others(monitor) -> dict:
    """The bounds of the conformal methods the monitor keeps but does not serve."""
    return {m: b for m, b in monitor.postprocessor.conformal.bounds.items()
            if b is not monitor.bounds}


def val_episodes(cfg, config: str) -> int:
    """How many episodes the config's val split gets (of its evaluation episodes when it
    has them, else of all episodes)."""
    import inspect

    import yaml

    from safepred.data.datamodule import SequenceDataModule

    default = inspect.signature(SequenceDataModule).parameters["splits"].default
    splits = (yaml.safe_load(Path(config).read_text()).get("data") or {}).get("splits",
                                                                              default)
    if cfg.eval_episodes:
        return round(cfg.eval_episodes * splits[2] / sum(splits[1:]))
    return round(cfg.episodes * splits[2] / sum(splits))


def val_sized_coverage(bounds, g: np.ndarray, phi: np.ndarray, eps: np.ndarray, size: int,
                       draws: int, seed: int) -> np.ndarray:
    """Per bin, the mean coverage over ``draws`` fresh test sets of ``size`` episodes, each
    drawn with replacement from the fresh episodes (an episode bootstrap: sets drawn
    without replacement from a pool not much larger than them would vary less than
    independent test sets do); nan where a bin gets no window."""
    if draws <= 0 or size < 1:
        return np.full(len(bounds.bounds), np.nan)
    sets = episode_resamples(len(eps), eps, np.random.default_rng(seed), draws, size)
    per = np.array([empirical_coverage(bounds, g[m], phi[m], seed=seed + r)["per_bin"]
                    for r, m in enumerate(sets)])
    with np.errstate(all="ignore"):
        return np.nanmean(per, 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--model", required=True)
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--max_steps", type=int, default=None,
                    help="episode length (default: the config's evaluation episodes')")
    ap.add_argument("--test_sets", type=int, default=40,
                    help="draws of val-sized fresh test sets for the per-bin coverage (0: none)")
    ap.add_argument("--root", default=None, help="where the audit episodes go")
    ap.add_argument("--figure", default="coverage_audit.png", help="per-bin coverage figure")
    args = ap.parse_args()
    base = config_from_args(["--config", args.config])
    root = Path(args.root or f"{base.root}-audit-seed{args.seed}")
    steps = args.max_steps or (base.eval_max_steps if base.eval_episodes else None) \
        or base.max_steps
    audit = dataclasses.replace(base, root=str(root), seed=args.seed, episodes=args.episodes,
                                eval_episodes=0, max_steps=steps)
    share_controller(base, audit)
    store = collect(audit)
    monitor = safepred.load(args.model)
    label = monitor.info.get("label", "at")
    scores = [[] for _ in monitor.horizons]
    raws = [[] for _ in monitor.horizons]
    truth = [[] for _ in monitor.horizons]
    groups = [[] for _ in monitor.horizons]
    for e, name in enumerate(store.names()):
        ep = store.load(name)
        out = monitor.predict_episode(np.asarray(ep.images), np.asarray(ep.actions))
        if not out:
            continue
        ends = np.arange(monitor.window - 1, len(ep))
        y, known = future_labels(np.asarray(ep.safe), monitor.horizons, label, ends,
                                 ep.meta.get("end") == "failure")
        for j in range(len(monitor.horizons)):
            scores[j].append(out["p_safe"][known[:, j], j])
            raws[j].append(out["raw"][known[:, j], j])
            truth[j].append(y[known[:, j], j])
            groups[j].append(np.full(int(known[:, j].sum()), e))
    val_size = val_episodes(base, args.config)
    print(f"{len(store)} fresh episodes of up to {steps} steps (seed {args.seed}), "
          f"model {args.model}")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.5 * len(monitor.horizons), 3.5))
    axes = np.atleast_1d(fig.subplots(1, len(monitor.horizons)))
    for j, k in enumerate(monitor.horizons):
        g, phi = np.concatenate(scores[j]), np.concatenate(truth[j]).astype(float)
        methods = {"valid": monitor.bounds[j],
                   **{m: b[j] for m, b in _others(monitor).items()}}
        for i, (method, b) in enumerate(methods.items()):
            per_bin = empirical_coverage(b, g, phi, seed=100 + j)["per_bin"]
            mids = (b.edges[:-1] + b.edges[1:]) / 2
            axes[j].plot(mids, per_bin, "o-" if i == 0 else "s--", label=method)
        axes[j].axhline(1 - monitor.bounds[j].alpha, color="r", lw=1, ls=":")
        axes[j].set(title=f"k={k}: per-bin coverage, fresh episodes", xlabel="P(safe) bin",
                    ylabel="coverage", ylim=(0, 1.02))
        axes[j].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.figure, dpi=90)
    print(f"figure: {args.figure}")
    for j, k in enumerate(monitor.horizons):
        g, phi = np.concatenate(scores[j]), np.concatenate(truth[j]).astype(float)
        eps = np.concatenate(groups[j])
        for method, others in _others(monitor).items():
            other = others[j]
            oc = empirical_coverage(other, g, phi, seed=100 + j)
            print(f"\nk={k} {method}: coverage {oc['coverage']:.3f}; mean bound "
                  f"{other.mean_bound:.3f}, widest {other.bounds.max():.3f}; bins below "
                  f"{1 - other.alpha:.2f}: {int(np.sum(oc['per_bin'] < 1 - other.alpha))} "
                  f"of {int(np.isfinite(oc['per_bin']).sum())}")
        raw = np.concatenate(raws[j])
        change = ece_change(raw, g, phi, eps, seed=j)
        name = monitor.calibrators[j].name if monitor.calibrators else "none"
        print(f"\nk={k} calibration ({name}): "
              f"ECE raw {change['ece_raw']:.4f} -> calibrated {change['ece_calibrated']:.4f} "
              f"(change {change['ece_change']:+.4f} +- {change['ece_change_se']:.4f}, "
              f"calibrated se {change['ece_calibrated_se']:.4f}); Brier raw "
              f"{brier_score(raw, phi):.4f} -> calibrated {brier_score(g, phi):.4f}")
        bounds = monitor.bounds[j]
        cov = empirical_coverage(bounds, g, phi, seed=100 + j)
        sets = val_sized_coverage(bounds, g, phi, eps, val_size, args.test_sets,
                                  seed=200 + j)
        bins = bounds.bin_of(g)
        print(f"\nk={k} valid: {len(g)} windows, unsafe {1 - phi.mean():.3f}; coverage "
              f"{cov['coverage']:.3f}; mean bound {bounds.mean_bound:.3f}, widest "
              f"{bounds.bounds.max():.3f}; bins below {1 - bounds.alpha:.2f}: "
              f"{int(np.sum(cov['per_bin'] < 1 - bounds.alpha))}")
        print("  bin  p_safe range    bound  windows  episodes  mean g  observed  coverage"
              "  val-sized sets")
        for b in range(len(bounds.bounds)):
            sel = bins == b
            if not sel.any():
                continue
            print(f"  {b:3d}  [{bounds.edges[b]:.3f}, {bounds.edges[b + 1]:.3f})  "
                  f"{bounds.bounds[b]:.3f}  {int(sel.sum()):7d}  {len(np.unique(eps[sel])):8d}  "
                  f"{g[sel].mean():.3f}   {phi[sel].mean():.3f}     {cov['per_bin'][b]:.2f}"
                  f"      {sets[b]:.3f}")


if __name__ == "__main__":
    main()
