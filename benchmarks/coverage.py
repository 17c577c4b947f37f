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

With ``--draws D``, the repeated-draw audit, the guarantee's real test: the fresh episodes
are a pool; D times, cal, val and test splits of the config's sizes are drawn from it (whole
episodes), the post-processor is fitted on that cal and val as the fit would (calibrator
choice, bin count, valid bounds), and each bin's rate on the rest of the pool (everything
but cal and val: a population nothing was fitted on) is checked against its interval. Per
horizon and bin: the miss rate over draws with its 95 % Clopper-Pearson interval, the mean
and widest bound, and the miss rate on a fresh set of val's size drawn from the rest (the
size the valid bound is built to cover); per horizon: the mean bound's spread over
draws, the population ECE raw and calibrated; and the share of draws whose own test
split misses two or more bins beyond its noise (``conformal.bin_report``): how often one
run is a gamble. ``--sizes`` overrides the cal / val / test episode counts (to choose
them); the predictor stays the model's.

    python benchmarks/coverage.py --config conf/donkey.yaml \\
        --model models:/safepred-donkey@champion --episodes 300 --seed 1
    python benchmarks/coverage.py --config conf/donkey.yaml \\
        --model models:/safepred-donkey@champion --episodes 1000 --seed 11 --draws 40
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections import Counter
from pathlib import Path

import numpy as np
import yaml
from scipy.stats import beta as beta_dist
from tqdm.auto import tqdm

import safepred
from safepred.calibration.conformal import bin_report, empirical_coverage
from safepred.calibration.metrics import brier_score, ece, ece_change, episode_resamples
from safepred.calibration.postprocess import (
    CalibrationConfig,
    ConformalConfig,
    PostProcessor,
    Scored,
)
from safepred.collect import config_from_args
from safepred.collection import collect, share_controller
from safepred.evaluation import cached_scores


def _others(monitor) -> dict:
    """The bounds of the conformal methods the monitor keeps but does not serve."""
    return {m: b for m, b in monitor.postprocessor.conformal.bounds.items()
            if b is not monitor.bounds}


def split_episodes(cfg, config: str) -> dict[str, int]:
    """How many episodes the config's cal, val and test splits get (of its evaluation
    episodes when it has them, else of all episodes)."""
    import inspect

    from safepred.data.datamodule import SequenceDataModule

    default = inspect.signature(SequenceDataModule).parameters["splits"].default
    splits = (yaml.safe_load(Path(config).read_text()).get("data") or {}).get("splits",
                                                                              default)
    if cfg.eval_episodes:
        total, shares = cfg.eval_episodes, splits[1:]
    else:
        total, shares = cfg.episodes, splits
    return {name: round(total * share / sum(shares))
            for name, share in zip(("cal", "val", "test"), splits[1:], strict=True)}


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """The exact binomial interval of a rate of ``k`` in ``n``."""
    a = (1 - level) / 2
    lo = 0.0 if k == 0 else float(beta_dist.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(beta_dist.ppf(1 - a, k + 1, n - k))
    return lo, hi


def repeated_draws(s: dict[str, np.ndarray], horizons: list[int], sizes: dict[str, int],
                   calibration: CalibrationConfig, conformal: ConformalConfig, draws: int,
                   seed: int, executor: str = "local", ray_address: str | None = None) -> dict:
    """The repeated-draw audit of the pool ``s`` (``score_store``'s arrays; module doc).

    The draws' splits are drawn here, one after another from ``seed``; each draw is then
    fitted and judged on its own (``one_draw``), here or, with ``executor="ray"``, as a
    Ray task on the cluster at ``ray_address`` (the same rows either way).

    Returns ``bins``: one row per draw, horizon and bin (bound, population gap, miss);
    ``bands``: one row per draw, horizon and tenth of P(safe) (the band's population gap
    against its windows' mean served bound, the widest bin span in it);
    ``draws``: one row per draw and horizon (mean bound, bins, the test split's verdicts,
    population ECE raw and calibrated)."""
    episodes = np.unique(s["episode"])
    n_cal, n_val, n_test = sizes["cal"], sizes["val"], sizes["test"]
    if len(episodes) < n_cal + n_val + 2 * n_test:
        raise SystemExit(f"a pool of {len(episodes)} episodes cannot give cal / val / test of "
                         f"{n_cal} / {n_val} / {n_test} and a population beyond them: collect "
                         "more (--episodes)")
    conformal = dataclasses.replace(conformal, methods=["valid"], resplits=0)
    rng = np.random.default_rng(seed)
    plans = []
    for _ in range(draws):
        perm = rng.permutation(episodes)
        rest = perm[n_cal + n_val:]
        plans.append({"cal": perm[:n_cal], "val": perm[n_cal:n_cal + n_val], "rest": rest,
                      "test": rest[:n_test],
                      "fresh": rng.permutation(rest)[:n_val]})  # a fresh set as large as val
    settings = (horizons, calibration, conformal, seed)
    rows: list = [None] * draws
    if executor == "ray":
        from safepred.cluster import tasks

        bar = tqdm(total=draws, desc="draws on Ray")
        for d, result, error in tasks(one_draw, [(d, plans[d]) for d in range(draws)],
                                      ray_address, shared=(s, settings), by_value=True):
            if error is not None:
                raise SystemExit(f"draw {d} failed on the Ray cluster: {error}")
            rows[d] = result
            bar.update()
        bar.close()
    else:
        rows = [one_draw(s, settings, d, plans[d]) for d in tqdm(range(draws), desc="draws")]
    return {key: [r for draw in rows for r in draw[key]] for key in ("bins", "draws", "bands")}


def one_draw(s: dict[str, np.ndarray], settings: tuple, d: int, plan: dict) -> dict:
    """Draw ``d`` of the audit: the post-processor fitted on its cal and val as a fit
    would, each bin and band judged on the rest of the pool (``repeated_draws``)."""
    horizons, calibration, conformal, seed = settings
    raw, y, known, ep = s["raw"], s["y"].astype(float), s["known"], s["episode"]
    bin_rows, draw_rows, band_rows = [], [], []

    def split(units):
        sel = np.isin(ep, units)
        return Scored(raw[sel], y[sel], known[sel], ep[sel])

    post = PostProcessor(calibration, conformal).fit(split(plan["cal"]), split(plan["val"]))
    g = post.calibration(raw)
    in_pop, in_test = np.isin(ep, plan["rest"]), np.isin(ep, plan["test"])
    in_fresh = np.isin(ep, plan["fresh"])
    for j, k in enumerate(horizons):
        b = post.bounds[j]
        pop = in_pop & known[:, j]
        gp, yp, ep_pop = g[pop, j], y[pop, j], ep[pop]
        bins = b.bin_of(gp)
        f = in_fresh & known[:, j]
        gf, yf = g[f, j], y[f, j]
        fresh_bins = b.bin_of(gf)
        for i, c in enumerate(b.bounds):
            sel = bins == i
            if not sel.any():
                continue
            gap = float(gp[sel].mean() - yp[sel].mean())
            fs = fresh_bins == i
            set_gap = float(gf[fs].mean() - yf[fs].mean()) if fs.any() else 0.0
            bin_rows.append({"draw": d, "k": k, "bin": i, "bins": len(b.bounds),
                             "bound": float(c), "gap": gap, "miss": abs(gap) > c,
                             "set_gap": set_gap, "miss_set": abs(set_gap) > c,
                             "windows": int(sel.sum()),
                             "episodes": int(len(np.unique(ep_pop[sel]))),
                             "val_episodes": int(b.bin_groups[i])})
        # local coverage: windows by tenths of P(safe), each band's true rate against
        # its windows' served interval (their bins' bounds, on average)
        served = b.bounds[bins]
        band = np.minimum((gp * 10).astype(int), 9)
        for q in np.unique(band):
            sel = band == q
            gap = float(gp[sel].mean() - yp[sel].mean())
            band_rows.append({"draw": d, "k": k, "band": int(q), "gap": gap,
                              "bound": float(served[sel].mean()),
                              "miss": abs(gap) > served[sel].mean(),
                              "span": float(b.span(gp[sel]).max()),
                              "windows": int(sel.sum()),
                              "episodes": int(len(np.unique(ep_pop[sel])))})
        t = in_test & known[:, j]
        verdicts = [r["verdict"] for r in bin_report(b, g[t, j], y[t, j], ep[t],
                                                     seed=seed + d)]
        draw_rows.append({"draw": d, "k": k, "bins": len(b.bounds),
                          "mean_bound": b.mean_bound, "widest": float(b.bounds.max()),
                          "test_beyond": verdicts.count("missed_beyond_noise"),
                          "test_within": verdicts.count("missed_within_noise"),
                          "ece_raw": ece(raw[pop, j], yp), "ece_calibrated": ece(gp, yp),
                          "calibrator": post.calibration.calibrators[j].name})
    return {"bins": bin_rows, "draws": draw_rows, "bands": band_rows}


def summarize_audit(audit: dict, horizons: list[int]) -> dict:
    """Per horizon: draws, the bin with the highest miss rate (its misses, draws and
    Clopper-Pearson interval), the mean bound, its sd/mean and the widest, calibrated ECE;
    and the draws whose own test split misses two bins or more beyond its noise."""
    per_k = {}
    for k in horizons:
        rows = [r for r in audit["bins"] if r["k"] == k]
        # the bin with the highest miss rate (of equal rates, the one drawn most often)
        counts = [(sum(r["miss"] for r in rows if r["bin"] == i),
                   sum(r["bin"] == i for r in rows)) for i in {r["bin"] for r in rows}]
        worst, n = max(counts, key=lambda mc: (mc[0] / mc[1], mc[1]))
        d = [r for r in audit["draws"] if r["k"] == k]
        mb = np.array([r["mean_bound"] for r in d])
        per_k[k] = {"draws": len(d), "worst_misses": worst, "worst_draws": n,
                    "worst_ci": clopper_pearson(worst, n), "mean_bound": float(mb.mean()),
                    "sd_over_mean": float(mb.std() / mb.mean()),
                    "widest": max(r["widest"] for r in d),
                    "ece_calibrated": float(np.mean([r["ece_calibrated"] for r in d]))}
    beyond = Counter()
    for r in audit["draws"]:
        beyond[r["draw"]] += r["test_beyond"]
    draws = len({r["draw"] for r in audit["draws"]})
    return {"horizons": per_k, "draws": draws,
            "gambles": sum(v >= 2 for v in beyond.values())}


def attach_audit(client, model_uri: str, summary: dict, how: str) -> str:
    """Append the audit's summary to the registered version's model card (its
    description; a later audit replaces it) and tag the version ``audit``; returns the
    version. ``how``: the pool and the drawn sizes, in words."""
    name, _, ref = model_uri.removeprefix("models:/").partition("/")
    if "@" in name:
        name, ref = name.split("@", 1)
        version = client.get_model_version_by_alias(name, ref)
    else:
        version = client.get_model_version(name, ref)
    lines = ["## Repeated-draw audit", "", how, "",
             "| horizon | most misses of a bin (95 % CI) | mean bound | sd / mean | widest | "
             "ECE calibrated |", "|---|---|---|---|---|---|"]
    for k, r in summary["horizons"].items():
        lo, hi = r["worst_ci"]
        lines.append(f"| {k} | {r['worst_misses']} of {r['worst_draws']} ({lo:.3f}-{hi:.3f}) | "
                     f"{r['mean_bound']:.3f} | {r['sd_over_mean']:.3f} | {r['widest']:.3f} | "
                     f"{r['ece_calibrated']:.4f} |")
    lines += ["", f"Draws whose own test split misses two bins or more beyond its noise: "
                  f"{summary['gambles']} of {summary['draws']}."]
    card = (version.description or "").split("\n## Repeated-draw audit")[0].rstrip("\n")
    client.update_model_version(name, version.version,
                                description=card + "\n\n" + "\n".join(lines) + "\n")
    worst = max(r["worst_misses"] / r["worst_draws"] for r in summary["horizons"].values())
    client.set_model_version_tag(name, version.version, "audit",
                                 f"{summary['draws']} draws: worst bin miss rate {worst:.3f}, "
                                 f"{summary['gambles']} gambles")
    return str(version.version)


def print_audit(audit: dict, horizons: list[int], alpha: float) -> None:
    """The audit's tables (see ``repeated_draws``)."""
    bins, per_draw = audit["bins"], audit["draws"]
    draws = len({r["draw"] for r in per_draw})
    print(f"\nrepeated-draw audit: {draws} draws")
    print("  k   bin  draws  misses  miss rate (95 % CI)     val-sized set: miss rate (95 % CI)"
          "  mean bound  widest  population episodes  val episodes")
    for k in horizons:
        rows = [r for r in bins if r["k"] == k]
        for i in sorted({r["bin"] for r in rows}):
            sel = [r for r in rows if r["bin"] == i]
            miss, n = sum(r["miss"] for r in sel), len(sel)
            lo, hi = clopper_pearson(miss, n)
            set_miss = sum(r.get("miss_set", False) for r in sel)
            slo, shi = clopper_pearson(set_miss, n)
            flag = "  <-- above alpha" if lo > alpha or slo > alpha else ""
            print(f"  {k:<3d} {i:3d}  {n:5d}  {miss:6d}  {miss / n:.3f} ({lo:.3f}-{hi:.3f})"
                  f"      {set_miss / n:.3f} ({slo:.3f}-{shi:.3f})"
                  f"              {np.mean([r['bound'] for r in sel]):.3f}     "
                  f"{max(r['bound'] for r in sel):.3f}   "
                  f"{np.mean([r['episodes'] for r in sel]):9.0f}        "
                  f"{np.mean([r['val_episodes'] for r in sel]):6.0f}{flag}")
    print("\n  k   bins (draws)        mean bound  sd/mean  widest  ECE raw  ECE calibrated"
          "  calibrators")
    summary = summarize_audit(audit, horizons)
    for k in horizons:
        rows = [r for r in per_draw if r["k"] == k]
        row = summary["horizons"][k]
        qs = dict(Counter(r["bins"] for r in rows))
        names = dict(Counter(r["calibrator"] for r in rows))
        print(f"  {k:<3d} {str(qs):18s}  {row['mean_bound']:.3f}       "
              f"{row['sd_over_mean']:.3f}    {row['widest']:.3f}   "
              f"{np.mean([r['ece_raw'] for r in rows]):.4f}   {row['ece_calibrated']:.4f}"
              f"          {names}")
    print("\n  local coverage, windows by tenths of P(safe): k   band  draws  misses  miss rate "
          "(95 % CI)  mean |gap|  mean served bound  widest bin span  population episodes")
    for k in horizons:
        rows = [r for r in audit.get("bands", []) if r["k"] == k]
        for q in sorted({r["band"] for r in rows}):
            sel = [r for r in rows if r["band"] == q]
            miss, n = sum(r["miss"] for r in sel), len(sel)
            lo, hi = clopper_pearson(miss, n)
            flag = "  <-- above alpha" if lo > alpha else ""
            print(f"  {k:<3d} {q / 10:.1f}-{(q + 1) / 10:.1f}  {n:5d}  {miss:6d}  "
                  f"{miss / n:.3f} ({lo:.3f}-{hi:.3f})  "
                  f"{np.mean([abs(r['gap']) for r in sel]):.3f}       "
                  f"{np.mean([r['bound'] for r in sel]):.3f}              "
                  f"{max(r['span'] for r in sel):.3f}            "
                  f"{np.mean([r['episodes'] for r in sel]):6.0f}{flag}")
    gambles = summary["gambles"]
    lo, hi = clopper_pearson(gambles, draws)
    within = sum(r["test_within"] for r in per_draw)
    print(f"\n  draws whose own test split misses >= 2 bins beyond its noise: {gambles} of "
          f"{draws} ({gambles / draws:.3f}, 95 % CI {lo:.3f}-{hi:.3f}); bins missed within "
          f"the test split's noise: {within / draws:.2f} per draw")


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


def _pairs(items: list[str]) -> dict:
    """KEY=VALUE arguments as a dict (values read as YAML: 10, 0.05, [2, 5], null)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"expected KEY=VALUE, got {item!r}")
        out[key] = yaml.safe_load(value)
    return out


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
    ap.add_argument("--draws", type=int, default=0,
                    help="the repeated-draw audit: draws of cal / val / test from the pool")
    ap.add_argument("--sizes", type=int, nargs=3, default=None, metavar=("CAL", "VAL", "TEST"),
                    help="episodes of the drawn splits (default: the config's)")
    ap.add_argument("--out", default=None, help="the audit's rows as JSON")
    ap.add_argument("--conformal", nargs="*", default=[], metavar="KEY=VALUE",
                    help="conformal settings for the drawn fits, over the config's "
                         "(min_episodes=10 q=5 ...)")
    ap.add_argument("--calibration", nargs="*", default=[], metavar="KEY=VALUE",
                    help="calibration settings for the drawn fits, over the config's")
    ap.add_argument("--scores", default=None,
                    help="an .npz of the pool's scores: read if it exists, else written "
                         "(another audit of the same pool and model skips the scoring)")
    ap.add_argument("--figure", default="coverage_audit.png", help="per-bin coverage figure")
    ap.add_argument("--executor", choices=["local", "ray"], default="local",
                    help="where the draws run: here, or as Ray tasks (pip install "
                         "safepred[ray]); the same rows either way")
    ap.add_argument("--ray_address", default=None,
                    help="the Ray cluster (auto, ray://host:10001; default: this machine)")
    ap.add_argument("--attach", action="store_true",
                    help="append the audit to the registered version's model card")
    args = ap.parse_args()
    base = config_from_args(["--config", args.config])
    root = Path(args.root or f"{base.root}-audit-seed{args.seed}")
    steps = args.max_steps or base.eval_steps
    audit = base.plain(root=str(root), seed=args.seed, episodes=args.episodes, max_steps=steps)
    share_controller(base, audit)
    store = collect(audit)
    monitor = safepred.load(args.model)
    pool = cached_scores(monitor, store, args.scores)
    scores, raws, truth, groups = [], [], [], []
    for j in range(len(monitor.horizons)):
        ok = pool["known"][:, j]
        scores.append(pool["p_safe"][ok, j])
        raws.append(pool["raw"][ok, j])
        truth.append(pool["y"][ok, j])
        groups.append(pool["episode"][ok])
    val_size = split_episodes(base, args.config)["val"]
    print(f"{len(store)} fresh episodes of up to {steps} steps (seed {args.seed}), "
          f"model {args.model}")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.5 * len(monitor.horizons), 3.5))
    axes = np.atleast_1d(fig.subplots(1, len(monitor.horizons)))
    for j, k in enumerate(monitor.horizons):
        g, phi = scores[j], truth[j].astype(float)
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
        g, phi = scores[j], truth[j].astype(float)
        eps = groups[j]
        for method, others in _others(monitor).items():
            other = others[j]
            oc = empirical_coverage(other, g, phi, seed=100 + j)
            print(f"\nk={k} {method}: coverage {oc['coverage']:.3f}; mean bound "
                  f"{other.mean_bound:.3f}, widest {other.bounds.max():.3f}; bins below "
                  f"{1 - other.alpha:.2f}: {int(np.sum(oc['per_bin'] < 1 - other.alpha))} "
                  f"of {int(np.isfinite(oc['per_bin']).sum())}")
        raw = raws[j]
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
    if args.draws > 0:
        conf = yaml.safe_load(Path(args.config).read_text()) or {}
        sizes = dict(zip(("cal", "val", "test"), args.sizes, strict=True)) if args.sizes \
            else split_episodes(base, args.config)
        print(f"\ndrawn splits: cal / val / test {sizes['cal']} / {sizes['val']} / "
              f"{sizes['test']} episodes of {len(np.unique(pool['episode']))}")
        settings = {section: {**(conf.get(section) or {}), **_pairs(getattr(args, section))}
                    for section in ("calibration", "conformal")}
        print(f"settings of the drawn fits: {settings}")
        audit = repeated_draws(pool, monitor.horizons, sizes,
                               CalibrationConfig(**settings["calibration"]),
                               ConformalConfig(**settings["conformal"]),
                               args.draws, args.seed, args.executor, args.ray_address)
        print_audit(audit, monitor.horizons, monitor.bounds[0].alpha)
        if args.attach:
            import mlflow

            if not args.model.startswith("models:/"):
                raise SystemExit("--attach needs a registered model (models:/<name>/<version> "
                                 f"or models:/<name>@<alias>), got {args.model}")

            from safepred.tracking import tracking_uri

            how = (f"{args.draws} draws of cal / val / test {sizes['cal']} / {sizes['val']} / "
                   f"{sizes['test']} episodes from {len(np.unique(pool['episode']))} fresh "
                   f"episodes (seed {args.seed}), refitted as the fit does; each bin checked "
                   "against the rest of the pool (`benchmarks/coverage.py`).")
            version = attach_audit(mlflow.MlflowClient(tracking_uri()), args.model,
                                   summarize_audit(audit, monitor.horizons), how)
            print(f"audit attached to {args.model} (version {version})")
        if args.out:
            Path(args.out).write_text(json.dumps({"sizes": sizes, "pool": int(len(store)),
                                                  "seed": args.seed, "settings": settings,
                                                  **audit}, default=bool))


if __name__ == "__main__":
    main()
