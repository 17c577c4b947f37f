import mlflow
import pytest

from safepred.errors import ConfigError
from safepred.report import main, runs_table


@pytest.fixture()
def store(tmp_path, monkeypatch):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    client = mlflow.MlflowClient(uri)
    exp = client.create_experiment("donkey", artifact_location=str(tmp_path / "art"))
    for model, f1 in (("MonolithicCNN", 0.9), ("CompositeLatentPredictor", 0.8)):
        run = client.create_run(exp, tags={"model": model, "horizons": "30,60"})
        for k, v in ((30, f1), (60, f1 - 0.1)):
            client.log_metric(run.info.run_id, f"test/f1_k{k}", v)
        client.set_terminated(run.info.run_id)
    return uri


def test_table_lists_runs_sorted_by_metric(store):
    table = runs_table("donkey", ["f1"], sort="f1").splitlines()
    assert "f1 k60" in table[0] and len(table) == 4
    assert "MonolithicCNN" in table[2] and "0.800" in table[2]
    assert "CompositeLatentPredictor" in table[3]


def test_unknown_experiment_is_named(store, capsys):
    with pytest.raises(ConfigError, match="no experiment 'racing'"):
        runs_table("racing", ["f1"])
    assert main(["--experiment", "racing"]) == 2
    assert "found ['donkey'" in capsys.readouterr().err


def test_unfinished_runs_are_left_out_unless_asked(store, capsys):
    client = mlflow.MlflowClient(store)
    exp = client.get_experiment_by_name("donkey").experiment_id
    client.create_run(exp, tags={"model": "KilledTask", "horizons": "30,60"})  # RUNNING
    assert "KilledTask" not in runs_table("donkey", ["f1"])
    table = runs_table("donkey", ["f1"], unfinished=True)
    assert "KilledTask" in table and "RUNNING" in table


def test_an_unknown_metric_is_an_error_naming_the_choices(store, capsys):
    assert main(["--experiment", "donkey", "--sort", "bogus"]) == 2
    assert "unknown test metric 'bogus'" in capsys.readouterr().err


# ------------------------------------------------------------------ the defaults' table


def test_the_readme_table_is_the_one_generated_from_the_defaults_record():
    """README.md's results table is ``report --defaults --write``'s rendering of
    docs/results/defaults.json, which that command reads from the MLflow store."""
    import json

    from safepred.report import DEFAULTS, DEFAULTS_JSON, README, defaults_table, readme_block

    record = json.loads(DEFAULTS_JSON.read_text())
    assert readme_block(defaults_table(record)) in README.read_text()
    assert [d["config"] for d in record["defaults"]] == [d.config for d in DEFAULTS]


def test_a_configs_runs_are_found_by_the_config_they_logged(fitted_model, tmp_path,
                                                             monkeypatch):
    """A real fit's logged config.yaml makes it a run of its config file; a config that
    trains otherwise (one more epoch) has no run."""
    import yaml

    from safepred.report import Default, defaults_record

    monkeypatch.setenv("MLFLOW_TRACKING_URI", fitted_model.store)
    tiny = fitted_model.root / "tiny.yaml"
    (row,) = defaults_record((Default("Tiny", str(tiny), "tiny"),))["defaults"]
    assert row["measured"] and row["seeds"] == [0]
    assert row["horizons"][0]["f1"] == pytest.approx(fitted_model.results["test/f1_k3"])
    assert row["horizons"][1]["k"] == 6
    other = yaml.safe_load(tiny.read_text())
    other["trainer"]["max_epochs"] = 2
    (tmp_path / "other.yaml").write_text(yaml.safe_dump(other))
    (row,) = defaults_record((Default("Other", str(tmp_path / "other.yaml"), "x"),))["defaults"]
    assert not row["measured"]


def test_the_defaults_table_spreads_over_seeds_and_replaces_the_readmes(tmp_path,
                                                                        monkeypatch):
    """Runs of one config at one commit, seeds 0-2 (as a fit logs them: config.yaml,
    tags, test metrics): the seed-0 run's metrics, the seeds' mean and sd; a run of an
    older commit is left out; --write fills the README between its markers, and a README
    without them is one error."""
    import json
    import statistics

    import yaml

    from safepred.fit import parser as fit_parser
    from safepred.report import BEGIN, END, Default, defaults_record, defaults_table, write_defaults
    from tests.test_fit import TINY

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    conf = tmp_path / "tiny.yaml"
    conf.write_text(yaml.safe_dump(dict(TINY, collect=dict(TINY["collect"],
                                                           root=str(tmp_path / "d")))))
    p = fit_parser()
    client = mlflow.MlflowClient(uri)
    exp = client.create_experiment("donkey", artifact_location=str(tmp_path / "art"))
    f1 = {0: 0.9, 1: 0.8, 2: 0.85}
    for commit, seeds in (("old", [0]), ("new", [0, 1, 2])):
        for seed in seeds:
            cfg = p.parse_args(["--config", str(conf), f"--seed_everything={seed}"])
            run = client.create_run(exp, tags={"system": "donkey", "horizons": "3,6",
                                               "mlflow.source.git.commit": commit,
                                               "safepred.host": "box"})
            client.log_text(run.info.run_id, p.dump(cfg), "config.yaml")
            for k in (3, 6):
                client.log_metric(run.info.run_id, f"test/f1_k{k}",
                                  f1[seed] if commit == "new" else 0.1)
                client.log_metric(run.info.run_id, f"test/fpr_k{k}", 0.1 * (seed + 1))
            if commit == "new" and seed == 0:  # the served alarm per drive
                for key, value in (("warned", 0.95), ("incidents", 40), ("lead_median", 12),
                                   ("lead_p10", 4), ("interrupted", 0.25), ("good_runs", 8),
                                   ("nuisance_per_1000", 3.25)):
                    client.log_metric(run.info.run_id, f"test/episodes/{key}_any", value)
            client.set_terminated(run.info.run_id)
    record = defaults_record((Default("Tiny", str(conf), "tiny"),))
    (row,) = record["defaults"]
    assert row["commit"] == "new" and row["seeds"] == [0, 1, 2] and row["host"] == "box"
    k3 = row["horizons"][0]
    assert k3["f1"] == pytest.approx(0.9) and k3["coverage"] is None
    assert k3["f1_seeds"]["mean"] == pytest.approx(0.85)
    assert k3["f1_seeds"]["sd"] == pytest.approx(statistics.stdev([0.9, 0.8, 0.85]))
    table = defaults_table(record)
    assert "| Tiny (`" in table and "0.850 ± 0.050" in table and "commit new" in table
    assert "| 0.95 of 40, 12 steps | 0.25 of 8 |" in table.splitlines()[2]
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\n{BEGIN}\nold table\n{END}\n\nafter\n")
    write_defaults(record, readme, tmp_path / "results" / "defaults.json")
    text = readme.read_text()
    assert "old table" not in text and table in text and text.endswith("after\n")
    assert json.loads((tmp_path / "results" / "defaults.json").read_text()) == record
    readme.write_text("# no markers\n")
    with pytest.raises(ConfigError, match="no generated table to replace"):
        write_defaults(record, readme, tmp_path / "results" / "defaults.json")
