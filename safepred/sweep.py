"""Compare predictor variants like the paper, decide like an engineer:
``python -m safepred.sweep --config conf/donkey.yaml --variants all --seeds 3``.

One MLflow parent run per sweep, a nested child run per variant x seed (each a full
``safepred.fit``: stages are reused across variants sharing them, so variants with the same
encoder settings and seed train it once). A finished child is not rerun. Variants are
ranked on the selection split (cal: held out from training and early stopping; test
chooses nothing): the highest mean F1 over horizons and seeds among the variants whose
mean FPR is at most ``--max_fpr`` (default ``selection.MAX_FPR``, 0.1; when none meets
it, the lowest FPR; ``--max_fpr=null`` ranks on F1 alone); a variant of F1 0, an alarm
that never stops, ranks below every other. Test metrics are reported for
all, with their spread over seeds.
The sweep's parser is the fit's with the sweep's own settings (``--variants``,
``--seeds``, ``--name``) added: the rest of the parsed config (``--trainer.max_epochs=1``,
...) is every child fit's, given to the fit as a config object with the variant's
predictor merged in.
"""

from __future__ import annotations

import os
import sys
import warnings
from functools import cmp_to_key
from pathlib import Path
from typing import Any

import mlflow
import numpy as np
import yaml
from jsonargparse import ArgumentError
from matplotlib.figure import Figure

from safepred.cli import explain_parse_error
from safepred.cluster import check_executor
from safepred.console import quiet
from safepred.engine import fit as fit_run
from safepred.errors import ConfigError, run_main
from safepred.keys import source_digest
from safepred.selection import beats
from safepred.settings import parser as fit_parser
from safepred.staging import TRAINING_CODE
from safepred.tracking import experiment_id, tracking_uri

#: the predictor variants a sweep compares (package data: an installed safepred has them)
VARIANTS = Path(__file__).resolve().parent / "variants"
#: the sweep's own settings (the rest of its config is each child fit's)
OWN = ("variants", "seeds", "name", "executor", "ray")


def parser():
    """``python -m safepred.sweep``'s parser: the fit's, plus the sweep's own settings."""
    p = fit_parser()
    p.prog, p.description = "python -m safepred.sweep", __doc__
    p.add_argument("--variants", type=list[str] | str, default="all",
                   help=f"names from safepred/variants/ or 'all' ({', '.join(variant_names())})")
    p.add_argument("--seeds", type=int | list[int], default=3,
                   help="a count (seeds 0..n-1) or a list of seeds")
    p.add_argument("--name", type=str | None, default=None,
                   help="the sweep's name (default: from the config, variants and seeds)")
    p.add_argument("--executor", type=str, default="local",
                   help="local (one child after another, here) or ray (each child a Ray "
                        "task on the cluster at --ray.address; pip install safepred[ray])")
    p.add_argument("--ray.address", type=str | None, default=None,
                   help="the Ray cluster: auto, ray://host:10001, or none for Ray on this "
                        "machine alone")
    p.add_argument("--ray.cpus", type=float, default=1.0, help="CPUs each child holds")
    p.add_argument("--ray.gpus", type=float, default=0.0, help="GPUs each child holds")
    p.add_argument("--ray.retries", type=int, default=1,
                   help="how often a child whose worker died is started again")
    return p


def variant_names() -> list[str]:
    return sorted(p.stem for p in VARIANTS.glob("*.yaml"))


def parse_sweep(argv: list[str]):
    """(the sweep's parser, its parsed config); one clear error for bad input."""
    p = parser()
    p.exit_on_error = False
    try:
        return p, p.parse_args(argv)
    except ArgumentError as exc:
        raise ConfigError(explain_parse_error(str(exc), p)) from None


def child_config(p, base, variant: str, settings: dict[str, Any]):
    """A child fit's config object: the sweep's config with the variant's predictor
    merged in (as a later ``--config`` would be), then the sweep's ``settings`` for it."""
    cfg = base.clone()
    for key in OWN:
        cfg.pop(key, None)
    with warnings.catch_warnings():  # jsonargparse: init_args kept across class_path
        warnings.simplefilter("ignore")
        cfg = p.parse_object(yaml.safe_load((VARIANTS / f"{variant}.yaml").read_text()),
                             cfg)
    for key in OWN:
        cfg.pop(key, None)
    for key, value in settings.items():
        cfg[key] = value
    return cfg


def select(per_variant: dict[str, list[dict[str, float]]], max_fpr: float | None
           ) -> tuple[list[str], dict[str, tuple[float, float]]]:
    """Rank variants by the selection rule over their seeds' selection-split metrics. Each
    metrics dict must hold only ``cal/*`` keys (what the selection may read)."""
    scores = {}
    for variant, runs in per_variant.items():
        bad = [k for m in runs for k in m if not k.startswith("cal/")]
        if bad:
            raise ValueError(f"selection may read the cal split only, got {sorted(set(bad))}")
        f1 = [np.mean([v for k, v in m.items() if k.startswith("cal/f1_k")]) for m in runs]
        fpr = [v for m in runs for k, v in m.items() if k.startswith("cal/fpr_k") and v == v]
        # an FPR no seed could measure is unknown (nan), not zero (``selection.beats``)
        scores[variant] = (float(np.mean(f1)), float(np.mean(fpr)) if fpr else float("nan"))
    # the champion's rule (``selection.beats``), so a sweep and a registration agree

    def order(a: str, b: str) -> int:
        return -1 if beats(scores[a], scores[b], max_fpr) else \
            1 if beats(scores[b], scores[a], max_fpr) else 0

    return sorted(scores, key=cmp_to_key(order)), scores


def _seeds(value) -> list[int]:
    if isinstance(value, int):
        if value < 1:
            raise ConfigError(f"--seeds must be a count >= 1 or a list, got {value}")
        return list(range(value))
    return [int(s) for s in value]


def _parent(client, experiment_id: str, sweep: str):
    """The sweep's parent run (tagged ``sweep_parent``), or None before its first start."""
    runs = client.search_runs([experiment_id], f"tags.sweep_parent = '{sweep}'")
    return runs[0] if runs else None


def _child_runs(client, experiment_id: str, sweep: str) -> list:
    """Every child run of the sweep, whatever its status or code."""
    runs = client.search_runs([experiment_id], f"tags.sweep = '{sweep}'")
    return [r for r in runs if "variant" in r.data.tags]


def _children(client, experiment_id: str, sweep: str, code: str) -> dict[tuple[str, int], Any]:
    """The sweep's finished children that ran this training code (a child of other code
    is fitted again: its stages and numbers are not this code's)."""
    out = {}
    for r in _child_runs(client, experiment_id, sweep):
        if r.info.status == "FINISHED" and r.data.tags.get("code") == code:
            out.setdefault((r.data.tags["variant"], int(r.data.tags["seed"])), r)
    return out


def _abandoned(client, experiment_id: str, sweep: str) -> list:
    """The sweep's children still RUNNING: a sweep resumes after the one before it
    stopped, so these were left by a process that was killed mid-fit."""
    return [r for r in _child_runs(client, experiment_id, sweep)
            if r.info.status == "RUNNING"]


def sweep(argv: list[str]) -> dict[str, Any]:
    """Run (or resume) a sweep; returns its ranking, table and chosen default."""
    p, args = parse_sweep(argv)
    names = variant_names() if args.variants in ("all", ["all"]) else \
        ([args.variants] if isinstance(args.variants, str) else list(args.variants))
    unknown = [n for n in names if not (VARIANTS / f"{n}.yaml").is_file()]
    if unknown:
        raise ConfigError(f"unknown variants {unknown}; choose from {variant_names()} or all")
    seeds = _seeds(args.seeds)
    system = (args.collect.system if args.get("collect") else None) or "custom"
    name = args.name or f"{system}-{'+'.join(names)}-seeds{'.'.join(map(str, seeds))}"
    experiment = f"{system}-sweeps"
    client = mlflow.MlflowClient(tracking_uri())
    exp_id = experiment_id(experiment)
    parent = _parent(client, exp_id, name) or client.create_run(
        exp_id, run_name=name, tags={"sweep_parent": name, "variants": ",".join(names),
                                     "seeds": ",".join(map(str, seeds))})
    parent_id = parent.info.run_id
    client.set_tag(parent_id, "max_fpr", str(args.max_fpr))
    code = source_digest(*TRAINING_CODE)
    done = _children(client, exp_id, name, code)
    for run in _abandoned(client, exp_id, name):  # the child fits again below
        _mark_killed(client, run, "its sweep stopped mid-fit; resumed",
                     "left RUNNING by a stopped sweep")
    check_executor(args.executor, "--executor")
    total = len(names) * len(seeds)
    todo = []
    for i, (variant, seed) in enumerate((v, s) for v in names for s in seeds):
        tag = f"[sweep {i + 1}/{total}] {variant} seed {seed}"
        if (variant, seed) in done:
            print(f"{tag}: finished before, reused", flush=True)
            continue
        tags = {"mlflow.parentRunId": parent_id, "sweep": name, "variant": variant,
                "seed": str(seed), "code": code}
        todo.append((tag, child_config(p, args, variant, {
            "seed_everything": seed, "experiment": experiment, "register": False,
            "tags": {**(args.get("tags") or {}), **tags}})))
    if args.executor == "ray":
        _fit_on_ray(todo, args.ray, client, exp_id, name)
    for tag, cfg in todo if args.executor == "local" else ():
        print(f"{tag}: fitting", flush=True)
        fit_run(cfg)
    done = _children(client, exp_id, name, code)
    per_variant, ranked, scores, table = summarise(done, names, seeds, args.max_fpr)
    figures = sweep_figures(per_variant)
    client.log_text(parent_id, table, "sweep/table.md")
    for fname, fig in figures.items():
        client.log_figure(parent_id, fig, f"sweep/{fname}.png")
    client.set_tag(parent_id, "chosen", ranked[0])
    client.log_text(parent_id, yaml.safe_dump({"ranking": ranked, "selection_scores": {
        v: {"cal_f1": s[0], "cal_fpr": s[1]} for v, s in scores.items()},
        "rule": f"highest mean cal F1 with mean cal FPR <= {args.max_fpr}"}), "sweep/choice.yaml")
    client.set_terminated(parent_id, "FINISHED")
    print(table)
    print(f"chosen: {ranked[0]} (selection on cal; test chose nothing)")
    return {"parent_run": parent_id, "ranking": ranked, "table": table, "chosen": ranked[0]}


def _fit_child(cfg, cwd: str) -> None:
    """A child fit on a Ray worker, in the sweep's working directory (the config's
    relative paths are the sweep's; on a cluster that directory is a shared one)."""
    os.chdir(cwd)
    quiet()
    fit_run(cfg)


def _fit_on_ray(todo: list[tuple[str, Any]], ray_settings, client, exp_id: str,
                sweep_name: str) -> None:
    """Each child of ``todo`` as a Ray task (``cluster.tasks``): a child whose worker dies is
    started again ``ray.retries`` times, one that raised is left FAILED by its fit, and
    the sweep goes on. Once all have ended, a child run still RUNNING was left by a worker
    that died: it is marked KILLED (the child's retry, or a later sweep, fits it again)."""
    from safepred.cluster import tasks

    if not todo:
        return
    uri = tracking_uri()
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        # a relative store is this directory's: the workers are told where it lies
        os.environ["MLFLOW_TRACKING_URI"] = "sqlite:///" + os.path.abspath(
            uri.removeprefix("sqlite:///"))
    print(f"[sweep] {len(todo)} children on Ray ({ray_settings.address or 'this machine'}), "
          f"{ray_settings.cpus:g} CPUs and {ray_settings.gpus:g} GPUs each", flush=True)
    for i, _, error in tasks(_fit_child, [(cfg, os.getcwd()) for _, cfg in todo],
                             ray_settings.address, ray_settings.cpus, ray_settings.gpus,
                             ray_settings.retries):
        outcome = "finished" if error is None else \
            f"failed ({type(error).__name__}: {str(error).splitlines()[0][:200]})"
        print(f"{todo[i][0]}: {outcome}", flush=True)
    for run in _abandoned(client, exp_id, sweep_name):
        _mark_killed(client, run, "its Ray worker died mid-fit", "whose Ray worker died")


def _mark_killed(client, run, why: str, which: str) -> None:
    """Close a child run that no process will close (tagged ``abandoned: why``) as
    KILLED, and say so."""
    client.set_tag(run.info.run_id, "abandoned", why)
    client.set_terminated(run.info.run_id, "KILLED")
    print(f"[sweep] {run.data.tags['variant']} seed {run.data.tags.get('seed')}: a run "
          f"{which}, marked KILLED", flush=True)


def summarise(done: dict[tuple[str, int], Any], names: list[str], seeds: list[int],
              max_fpr: float | None) -> tuple[dict[str, list], list[str], dict, str]:
    """Rank the variants on their finished children and write the table.

    Also serves a sweep that has not finished (``python -m safepred.report --sweep``):
    a variant is ranked over the seeds it has, a variant with none is left out, and the
    table says how many of the planned children stand behind each row.

    Args:
        done: finished children by (variant, seed), as ``_children`` returns them.
        names: the sweep's variants, in its order.
        seeds: the sweep's planned seeds.
        max_fpr: the selection rule's bound on the mean cal FPR.

    Returns:
        The children per ranked variant, the ranking, the selection scores and the table.
    """
    per_variant = {v: [done[(v, s)] for s in seeds if (v, s) in done] for v in names}
    per_variant = {v: runs for v, runs in per_variant.items() if runs}
    if not per_variant:
        raise ConfigError("no child of this sweep has finished with this code; run the "
                          "sweep to fit them")
    ranked, scores = select({v: [{k: x for k, x in r.data.metrics.items()
                                  if k.startswith("cal/")} for r in runs]
                             for v, runs in per_variant.items()}, max_fpr)
    table = sweep_table(per_variant, ranked, scores, len(seeds))
    minutes = sum(_minutes(r) for runs in per_variant.values() for r in runs)
    finished = sum(len(runs) for runs in per_variant.values())
    table += (f"\n\n{finished} of {len(names) * len(seeds)} children, {minutes:.0f} min of "
              "fitting in all (a child that first needs a stage trains it; the variants "
              "after it that share the stage reuse it)")
    return per_variant, ranked, scores, table


def _minutes(run) -> float:
    """A finished child's wall time in minutes."""
    return ((run.info.end_time or run.info.start_time) - run.info.start_time) / 60_000


def _horizons(runs) -> list[str]:
    return runs[0].data.tags.get("horizons", "").split(",")


def sweep_table(per_variant: dict[str, list], ranked: list[str],
                scores: dict[str, tuple[float, float]], planned: int | None = None) -> str:
    """The ranked Markdown table: selection score, the seeds behind it (of ``planned``)
    and their fitting minutes, then per horizon the test metrics as mean ± spread (sd
    over seeds); last, where the children logged it, the state oracle's row (privileged,
    never a candidate: its AUROC, F1, FPR and Brier on the same test windows, over its
    distinct results; children on the same data and split share one)."""
    first = next(iter(per_variant.values()))
    ks = _horizons(first)

    def cell(runs, key):
        vals = [r.data.metrics[key] for r in runs if key in r.data.metrics]
        if not vals:
            return ""
        return f"{np.mean(vals):.3f} ± {np.std(vals):.3f}" if len(vals) > 1 else \
            f"{vals[0]:.3f}"

    head = ["rank", "variant", "cal F1 (select)", "cal FPR", "seeds", "fit min"]
    for k in ks:
        head += [f"AUROC k{k}", f"F1 k{k}", f"FPR k{k}", f"ECE raw→cal k{k}",
                 f"Brier cal k{k}", f"valid cov./bound k{k}", f"paper cov. k{k}"]
    head += ["calibrators"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for rank, v in enumerate(ranked, 1):
        runs = per_variant[v]
        row = [str(rank), v, f"{scores[v][0]:.3f}", f"{scores[v][1]:.3f}",
               f"{len(runs)}" + (f" of {planned}" if planned and planned != len(runs) else ""),
               f"{sum(_minutes(r) for r in runs):.1f}"]
        for k in ks:
            row += [cell(runs, f"test/auroc_k{k}"), cell(runs, f"test/f1_k{k}"),
                    cell(runs, f"test/fpr_k{k}"),
                    f"{cell(runs, f'test/ece_raw_k{k}')} → "
                    f"{cell(runs, f'test/ece_calibrated_k{k}')}",
                    cell(runs, f"test/brier_calibrated_k{k}"),
                    f"{cell(runs, f'conformal/valid/coverage_k{k}')} / "
                    f"{cell(runs, f'conformal/valid/mean_bound_k{k}')}",
                    cell(runs, f"conformal/paper/coverage_k{k}")]
        cals = sorted({r.data.tags.get("calibrator", "") for r in runs})
        row.append("; ".join(cals))
        lines.append("| " + " | ".join(row) + " |")
    oracle = _oracle_runs(per_variant, ks)
    if oracle:
        row = ["—", "state oracle (privileged, not deployable)", "", "", str(len(oracle)), ""]
        for k in ks:
            row += [cell(oracle, f"oracle/auroc_k{k}"), cell(oracle, f"oracle/f1_k{k}"),
                    cell(oracle, f"oracle/fpr_k{k}"), "", cell(oracle, f"oracle/brier_k{k}"),
                    "", ""]
        lines.append("| " + " | ".join(row + ["raw"]) + " |")
    return "\n".join(lines)


def _oracle_runs(per_variant: dict[str, list], ks: list[str]) -> list:
    """One child per distinct oracle result (the oracle depends on the data and its split,
    not on the variant): the runs whose ``oracle/*`` metrics stand for the oracle's row."""
    seen: dict[tuple, Any] = {}
    for runs in per_variant.values():
        for r in runs:
            # Brier is always finite (AUROC is NaN, and not logged, on a one-class split)
            key = tuple(r.data.metrics.get(f"oracle/brier_k{k}") for k in ks)
            if all(v is not None for v in key):
                seen.setdefault(key, r)
    return list(seen.values())


def sweep_figures(per_variant: dict[str, list]) -> dict[str, Any]:
    """F1 and FPR against the horizon (mean, with the seeds' spread) and valid bound
    against coverage, per variant."""
    fig = Figure(figsize=(12, 4))
    ax_f1, ax_fpr, ax_cov = fig.subplots(1, 3)
    for v, runs in per_variant.items():
        ks = [int(k) for k in _horizons(runs)]
        for ax, metric in ((ax_f1, "f1"), (ax_fpr, "fpr")):
            vals = np.array([[r.data.metrics.get(f"test/{metric}_k{k}", np.nan) for k in ks]
                             for r in runs])
            ax.errorbar(ks, np.nanmean(vals, 0), yerr=np.nanstd(vals, 0), marker="o",
                        capsize=3, label=v)
            ax.set(xlabel="horizon k", ylabel=f"test {metric.upper()}")
        cov = [r.data.metrics.get(f"conformal/valid/coverage_k{k}", np.nan)
               for r in runs for k in ks]
        bound = [r.data.metrics.get(f"conformal/valid/mean_bound_k{k}", np.nan)
                 for r in runs for k in ks]
        ax_cov.scatter(bound, cov, label=v, s=15)
    ax_cov.set(xlabel="mean valid bound", ylabel="valid coverage (test)")
    ax_f1.legend(fontsize=7)
    fig.tight_layout()
    return {"f1_fpr_vs_horizon": fig}


def main(argv: list[str] | None = None) -> int:
    quiet()
    return run_main(sweep, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    raise SystemExit(main())
