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
