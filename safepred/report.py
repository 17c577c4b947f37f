"""``python -m safepred.report``: one table of the runs of an experiment, to compare them.

    python -m safepred.report --experiment donkey [--metric f1 --metric fpr] [--sort f1]

One row per finished run (newest first, or sorted by a test metric at the longest
horizon): the model and its parts, and per horizon the chosen test metrics, then the
calibrated ECE and the valid conformal coverage. Printed as a Markdown table; the MLflow
UI shows the same runs.
"""

from __future__ import annotations

import sys

import mlflow

from safepred.errors import ConfigError, run_main
from safepred.tracking import tracking_uri

SORTS = ("f1", "fpr", "ece_raw", "ece_calibrated", "brier_raw", "brier_calibrated")


def runs_table(experiment: str, metrics: list[str], sort: str | None = None,
               unfinished: bool = False) -> str:
    """A Markdown table of ``experiment``'s finished runs (all runs with ``unfinished``)."""
    for name in [*metrics, *([sort] if sort else [])]:
        if name not in SORTS:
            raise ConfigError(f"unknown test metric {name!r}; choose from {list(SORTS)}")
    client = mlflow.MlflowClient(tracking_uri())
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        names = [e.name for e in client.search_experiments()]
        raise ConfigError(f"no experiment {experiment!r} in {tracking_uri()}; found {names}")
    runs = [r for r in client.search_runs([exp.experiment_id], order_by=["start_time DESC"])
            if unfinished or r.info.status == "FINISHED"]
    if not runs:
        raise ConfigError(f"experiment {experiment!r} has no finished run")
    horizons = runs[0].data.tags.get("horizons", "").split(",")
    if sort:
        key = f"test/{sort}_k{horizons[-1]}"
        runs.sort(key=lambda r: r.data.metrics.get(key, float("-inf")),
                  reverse=sort not in ("fpr", "ece_calibrated", "brier_calibrated"))
    cols = [(f"{m} k{k}", f"test/{m}_k{k}") for m in metrics for k in horizons]
    cols += [(f"ECE cal k{k}", f"test/ece_calibrated_k{k}") for k in horizons]
    cols += [("valid cov.", "conformal/valid/coverage"),
             ("re-split cov.", "conformal/valid/resplit_coverage")]
    head = ["run", "model", "encoder", "forecaster", "evaluator", *[c[0] for c in cols]]
    if unfinished:
        head.insert(1, "status")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in runs:
        t, m = r.data.tags, r.data.metrics
        cells = [r.info.run_id[:8], t.get("model", "?"), t.get("encoder", ""),
                 t.get("forecaster", ""), t.get("evaluator", "")]
        if unfinished:
            cells.insert(1, r.info.status)
        cells += [f"{m[key]:.3f}" if key in m else "" for _, key in cols]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def parser():
    """``python -m safepred.report``'s parser."""
    from safepred.cli import make_parser

    p = make_parser("python -m safepred.report", __doc__)
    p.add_argument("--experiment", type=str, required=True, help="e.g. donkey (one per system)")
    p.add_argument("--metric", type=list[str], default=["f1", "fpr"],
                   help="test metrics per horizon, e.g. [f1,fpr,ece_raw,brier_calibrated]")
    p.add_argument("--sort", type=str | None, default=None,
                   help="sort by this metric at the longest horizon")
    p.add_argument("--all", type=bool, default=False, nargs="?", const=True,
                   help="also list runs that did not finish (RUNNING, FAILED, KILLED)")
    p.add_argument("--sweep", type=str | None, default=None,
                   help="print this sweep's ranked table instead (its name; --experiment "
                        "<system>-sweeps)")
    p.add_argument("--code", type=str | None, default=None,
                   help="with --sweep: the children of this training code (a child's "
                        "'code' tag) instead of this code's")
    return p


def sweep_table(experiment: str, sweep: str, code: str | None = None) -> str:
    """A sweep's ranked table from its children as they stand, and the variant it chose.

    A sweep still running (or stopped before its last child) gets the table of the
    children finished so far with this training code, which a resume would reuse,
    and says how many are still to fit. A sweep whose children all ran other code gets
    the table it stored when it last finished, marked as such. ``code`` (a child's
    ``code`` tag) renders the children of that training code instead, marked as such.
    """
    from safepred.keys import source_digest
    from safepred.staging import TRAINING_CODE
    from safepred.sweep import _child_runs, _children, _parent, summarise

    client = mlflow.MlflowClient(tracking_uri())
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        raise ConfigError(f"no experiment {experiment!r} in {tracking_uri()}")
    parent = _parent(client, exp.experiment_id, sweep)
    if parent is None:
        names = sorted({r.data.tags.get("sweep_parent") for r in client.search_runs(
            [exp.experiment_id]) if "sweep_parent" in r.data.tags})
        raise ConfigError(f"no sweep {sweep!r} in {experiment!r}; found {names}")
    tags = parent.data.tags
    names = tags["variants"].split(",")
    seeds = [int(s) for s in tags["seeds"].split(",")]
    max_fpr = None if tags.get("max_fpr", "None") == "None" else float(tags["max_fpr"])
    mine = source_digest(*TRAINING_CODE)
    done = _children(client, exp.experiment_id, sweep, code or mine)
    total = len(names) * len(seeds)
    other = "" if (code or mine) == mine else \
        f"children of training code {code}, not this code ({mine}; a resume refits them)\n\n"
    if done:
        per_variant, ranked, _, table = summarise(done, names, seeds, max_fpr)
        finished = sum(map(len, per_variant.values()))  # the planned ones among them
        if finished == total:
            return f"{other}{table}\nchosen: {ranked[0]}"
        return (f"{other}sweep {sweep!r} has not finished: {finished} of {total} children "
                f"fitted by {'that' if other else 'this'} code (run the sweep again to fit "
                f"the rest)\n\n{table}\nleading so far: {ranked[0]} (not a choice until "
                "every child is in)")
    if code:
        found = sorted({r.data.tags["code"] for r in _child_runs(
            client, exp.experiment_id, sweep) if "code" in r.data.tags})
        raise ConfigError(f"sweep {sweep!r} has no finished child of code {code!r}; its "
                          f"children ran {found}")
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        try:
            path = client.download_artifacts(parent.info.run_id, "sweep/table.md", tmp)
        except Exception as err:  # noqa: BLE001 - MLflow raises several kinds
            raise ConfigError(f"sweep {sweep!r} has no child fitted by this code and no "
                              "stored table; run the sweep to fit them") from err
        table = Path(path).read_text()
    return (f"sweep {sweep!r}: no child fitted by this code; the table it stored when it "
            f"last finished (other code; a resume refits every child):\n\n{table}\n"
            f"chosen then: {tags.get('chosen', '?')}")


def _main(argv: list[str]) -> None:
    from safepred.cli import parse

    args = parse(parser(), argv)
    if args.sweep:
        print(sweep_table(args.experiment, args.sweep, args.code))
        return
    print(runs_table(args.experiment, args.metric, args.sort, args.all))


def main(argv: list[str] | None = None) -> int:
    return run_main(_main, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    raise SystemExit(main())
