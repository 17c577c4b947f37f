"""``python -m safepred.report``: one table of the runs of an experiment, to compare them.

    python -m safepred.report --experiment donkey [--metric f1 --metric fpr] [--sort f1]
    python -m safepred.report --defaults [--write]

One row per finished run (newest first, or sorted by a test metric at the longest
horizon): the model and its parts, and per horizon the chosen test metrics, then the
calibrated ECE and the valid conformal coverage. Printed as a Markdown table; the MLflow
UI shows the same runs.

``--defaults`` gives the README's results table instead: for each default config, the
runs whose resolved config is that file's (up to the seed), of the newest commit that
has a seed-0 run; the seed-0 run's test metrics, and the spread of F1 and FPR over that
commit's seeds. ``--write`` saves it to ``docs/results/defaults.json`` and replaces the
README's table with it (a test holds the two equal).
"""

from __future__ import annotations

# the fit's parser, the stage code and the sweep (Lightning, torch, the engine: seconds
# at import) are imported by the tables that need them, not by every report
import datetime
import os
import statistics
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mlflow
import yaml

from safepred.atomic import atomic_path, write_json_atomic
from safepred.cli import make_parser, parse
from safepred.errors import ConfigError, run_main
from safepred.keys import source_digest
from safepred.systems import system_name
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


@dataclass(frozen=True)
class Default:
    """A default config and how the README's results table names its row."""

    system: str
    config: str
    predictor: str


#: the rows of the README's results table
DEFAULTS = (
    Default("Donkey", "conf/donkey.yaml", "Transformer on VAE latents"),
    Default("CartPole", "conf/cartpole.yaml", "Transformer on state-supervised VAE latents"),
    Default("CarRacing", "conf/racing.yaml", "BiLSTM on VAE latents"),
    Default("Pendulum, an env none of us wrote", "conf/examples/pendulum.yaml",
            "Transformer on VAE latents"),
)
#: where ``--defaults --write`` keeps the table's numbers, and the README it renders into
DEFAULTS_JSON = Path("docs/results/defaults.json")
README = Path("README.md")
BEGIN = "<!-- defaults table: python -m safepred.report --defaults --write; do not edit -->"
END = "<!-- end of the defaults table -->"
#: the per-drive metrics of the served alarm the table gives (``test/episodes/<key>_any``)
EPISODE_KEYS = ("warned", "incidents", "lead_median", "lead_p10", "interrupted", "good_runs",
                "nuisance_per_1000")
#: settings that say how a run went, not what it trained or measured
RUN_ONLY = ("seed_everything", "tags", "experiment", "register", "alias", "champion",
            "data.root", "collect.progress", "collect.num_envs", "trainer.enable_progress_bar",
            "trainer.enable_model_summary")


def flat_settings(config: dict[str, Any]) -> dict[str, Any]:
    """A resolved fit config as dotted keys, without its ``RUN_ONLY`` settings."""
    flat: dict[str, Any] = {}

    def walk(d: dict[str, Any], pre: str) -> None:
        for k, v in d.items():
            if isinstance(v, dict) and v:
                walk(v, f"{pre}{k}.")
            else:
                flat[f"{pre}{k}"] = v

    walk(config, "")
    return {k: v for k, v in flat.items()
            if not any(k == r or k.startswith(f"{r}.") for r in RUN_ONLY)}


def _resolved(parser, path: str | Path) -> dict[str, Any]:
    """A config file as ``parser`` (the fit's) resolves it."""
    return yaml.safe_load(parser.dump(parser.parse_args(["--config", str(path)])))


@dataclass
class Setup:
    """What a default config trains and measures, to recognise its runs by their logged
    ``config.yaml``: ``settings`` as this code's fit parser resolves the file, and the
    ``system`` name its runs are tagged with."""

    parser: Any
    settings: dict[str, Any]
    system: str

    def ran(self, config_text: str) -> bool:
        """Whether a run of this config (any seed) logged ``config_text``: resolved by the
        same parser (a setting added since gets its default; one removed since, or a
        value it refuses, is no match), its settings are this config's."""
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "config.yaml"
            path.write_text(config_text)
            try:
                return flat_settings(_resolved(self.parser, path)) == self.settings
            except (Exception, SystemExit):  # noqa: BLE001 - jsonargparse refuses in many ways
                return False


def setup_of(path: str | Path) -> Setup:
    """The ``Setup`` of a config file as ``safepred fit`` resolves it."""
    from safepred.settings import parser as fit_parser

    if not Path(path).is_file():
        raise ConfigError(f"default config {path} does not exist; run from the repository root")
    p = fit_parser()
    p.exit_on_error = False  # a run's config this code refuses is no match, not an exit
    config = _resolved(p, path)
    return Setup(p, flat_settings(config), system_name(config["collect"]["system"],
                                                       config["collect"].get("system_kwargs")))


def _run_config(client: mlflow.MlflowClient, run_id: str) -> str | None:
    """A run's logged ``config.yaml`` (None: it has none)."""
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    with tempfile.TemporaryDirectory() as tmp:
        try:
            return Path(client.download_artifacts(run_id, "config.yaml", tmp)).read_text()
        except Exception:  # noqa: BLE001 - MLflow raises several kinds for a missing file
            return None


def _spread(values: list[float]) -> dict[str, float]:
    """Mean and sample standard deviation (0 for one value) over seeds."""
    return {"mean": statistics.fmean(values),
            "sd": statistics.stdev(values) if len(values) > 1 else 0.0, "n": len(values)}


def default_record(default: Default, client: mlflow.MlflowClient) -> dict[str, Any]:
    """The row of ``default``: its newest commit with a seed-0 run, that run's test
    metrics per horizon and the spread of F1 and FPR over the commit's seeds."""
    setup = setup_of(default.config)
    found = []
    for exp in client.search_experiments():
        token = None
        while True:
            page = client.search_runs([exp.experiment_id], f"attributes.status = 'FINISHED' "
                                      f"and tags.system = '{setup.system}'",
                                      max_results=1000, page_token=token)
            found += page
            token = page.token
            if not token:
                break
    found.sort(key=lambda r: r.info.start_time, reverse=True)  # newest first, over all
    runs = []
    for r in found:
        if "test/f1_k" + r.data.tags.get("horizons", "?").split(",")[0] not in r.data.metrics:
            continue
        text = _run_config(client, r.info.run_id)
        seed = (yaml.safe_load(text) or {}).get("seed_everything") if text else None
        if text is not None and type(seed) is int and setup.ran(text):  # a seed, not a bool
            runs.append((r, seed))
    seed0 = [r for r, seed in runs if seed == 0]
    if not seed0:
        return {"system": default.system, "config": default.config,
                "predictor": default.predictor, "measured": False}
    first = seed0[0]  # the newest
    commit = first.data.tags.get("mlflow.source.git.commit", "not recorded")
    per_seed: dict[Any, Any] = {}
    for r, seed in runs:  # newest first: the newest run of each seed at this commit
        if r.data.tags.get("mlflow.source.git.commit", "not recorded") == commit:
            per_seed.setdefault(seed, r)
    m = first.data.metrics
    horizons = [int(k) for k in first.data.tags["horizons"].split(",")]
    rows = []
    get = m.get
    for k in horizons:
        rows.append({
            "k": k, "f1": get(f"test/f1_k{k}"), "fpr": get(f"test/fpr_k{k}"),
            "ece": get(f"test/ece_calibrated_k{k}"),
            "coverage": get(f"conformal/valid/coverage_k{k}"),
            "bound": get(f"conformal/valid/mean_bound_k{k}"),
            "auroc": get(f"test/auroc_k{k}"), "oracle_auroc": get(f"oracle/auroc_k{k}"),
            "f1_seeds": _spread([r.data.metrics[f"test/f1_k{k}"] for r in per_seed.values()]),
            "fpr_seeds": _spread([r.data.metrics[f"test/fpr_k{k}"]
                                  for r in per_seed.values()])})
    return {"system": default.system, "config": default.config,
            "predictor": default.predictor, "measured": True, "commit": commit,
            "host": first.data.tags.get("safepred.host", "not recorded"),
            "date": first.info.start_time, "seeds": sorted(per_seed), "run": first.info.run_id,
            "horizons": rows,
            # the alarm a car acts on (any horizon's), per test drive, where the run has it
            "episodes": {key: m.get(f"test/episodes/{key}_any") for key in EPISODE_KEYS}
            if "test/episodes/warned_any" in m else None}


def defaults_record(defaults: tuple[Default, ...] = DEFAULTS) -> dict[str, Any]:
    """Every default's row, from the MLflow store in force."""
    client = mlflow.MlflowClient(tracking_uri())
    return {"defaults": [default_record(d, client) for d in defaults]}


def _cell(x: float | None, fmt: str = ".3f") -> str:
    return "" if x is None else "–" if x != x else format(x, fmt)


def defaults_table(record: dict[str, Any]) -> str:
    """The README's results table (Markdown) of a ``defaults_record``: per horizon the
    window metrics, and in a system's first row the served alarm per test drive (any
    horizon's alarm, seed 0), where its run has it."""
    head = ["system (config), predictor", "k", "test F1", "test FPR", "test ECE",
            "valid coverage (bound)", "F1 over seeds", "FPR over seeds",
            "test AUROC (state oracle)", "drives: incidents warned, lead median",
            "good drives stopped"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    notes = []
    for d in record["defaults"]:
        name = f"{d['system']} (`{d['config']}`), {d['predictor']}"
        if not d["measured"]:
            lines.append(f"| {name} | | not measured: no seed-0 run of this config in the "
                         "store |" + " |" * (len(head) - 3))
            continue
        e = d.get("episodes")
        per_drive = ["", ""] if not e else [
            f"{_cell(e['warned'], '.2f')} of {_cell(e['incidents'], '.0f')}, "
            f"{_cell(e['lead_median'], '.0f')} steps",
            f"{_cell(e['interrupted'], '.2f')} of {_cell(e['good_runs'], '.0f')}"]
        for i, h in enumerate(d["horizons"]):
            spread = [f"{h[c]['mean']:.3f} ± {h[c]['sd']:.3f}" if h[c]["n"] > 1 else
                      "one seed" for c in ("f1_seeds", "fpr_seeds")]
            oracle = f" ({_cell(h['oracle_auroc'])})" if h["oracle_auroc"] is not None else ""
            lines.append("| " + " | ".join([
                name if i == 0 else "", str(h["k"]), _cell(h["f1"]), _cell(h["fpr"]),
                _cell(h["ece"]), f"{_cell(h['coverage'])} ({_cell(h['bound'])})", *spread,
                _cell(h["auroc"]) + oracle, *(per_drive if i == 0 else ["", ""])]) + " |")
        day = datetime.datetime.fromtimestamp(d["date"] / 1000, datetime.UTC).date()
        notes.append(f"{d['system']}: commit {d['commit'][:7]}, host {d['host']}, {day}, "
                     f"seeds {', '.join(map(str, d['seeds']))}")
    return "\n".join(lines) + "\n\n" + "; ".join(notes) + "."


def readme_block(table: str) -> str:
    """The README's generated block around ``table``."""
    return f"{BEGIN}\n{table}\n{END}"


def write_defaults(record: dict[str, Any], readme: Path = README,
                   out: Path = DEFAULTS_JSON) -> None:
    """Save ``record`` and put its table into ``readme`` between the markers."""
    text = readme.read_text()
    if BEGIN not in text or END not in text:
        raise ConfigError(f"{readme} has no generated table to replace: put the lines "
                          f"{BEGIN!r} and {END!r} where it goes")
    write_json_atomic(out, record)
    before, rest = text.split(BEGIN, 1)
    after = rest.split(END, 1)[1]
    with atomic_path(readme) as tmp:
        tmp.write_text(before + readme_block(defaults_table(record)) + after)


def parser():
    """``python -m safepred.report``'s parser."""
    p = make_parser("python -m safepred.report", __doc__)
    p.add_argument("--experiment", type=str | None, default=None,
                   help="e.g. donkey (one per system)")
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
    p.add_argument("--defaults", type=bool, default=False, nargs="?", const=True,
                   help="the README's results table of the default configs instead")
    p.add_argument("--write", type=bool, default=False, nargs="?", const=True,
                   help=f"with --defaults: save it to {DEFAULTS_JSON} and the README")
    return p


def sweep_table(experiment: str, sweep: str, code: str | None = None) -> str:
    """A sweep's ranked table from its children as they stand, and the variant it chose.

    A sweep still running (or stopped before its last child) gets the table of the
    children finished so far with this training code, which a resume would reuse,
    and says how many are still to fit. A sweep whose children all ran other code gets
    the table it stored when it last finished, marked as such. ``code`` (a child's
    ``code`` tag) renders the children of that training code instead, marked as such.
    """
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
    args = parse(parser(), argv)
    if args.defaults:
        record = defaults_record()
        if args.write:
            write_defaults(record)
        print(defaults_table(record))
        return
    if not args.experiment:
        raise ConfigError("report needs --experiment (e.g. donkey), or --defaults")
    if args.sweep:
        print(sweep_table(args.experiment, args.sweep, args.code))
        return
    print(runs_table(args.experiment, args.metric, args.sort, args.all))


def main(argv: list[str] | None = None) -> int:
    return run_main(_main, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    raise SystemExit(main())
