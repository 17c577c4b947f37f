"""The tracking store: created once, safely, whoever starts first."""

import os
import subprocess
import sys

import pytest


@pytest.mark.slow  # 20-35 s: with the slow tests, to keep the default run under 5 min
def test_two_first_runs_started_together_share_one_new_store(tmp_path):
    """Two processes that open a store that does not exist yet, at the same moment, both
    get it (MLflow alone: one dies with 'table ... already exists') and the same
    experiment."""
    uri = f"sqlite:///{tmp_path}/mlruns/mlflow.db"
    code = ("import sys, time; from safepred.tracking import experiment_id; "
            "time.sleep(max(0.0, float(sys.argv[1]) - time.time())); "
            "print(experiment_id('donkey'))")
    import time

    env = dict(os.environ, MLFLOW_TRACKING_URI=uri)
    for attempt in range(2):
        start = str(time.time() + 4.0)  # both past their imports, then at once
        procs = [subprocess.Popen([sys.executable, "-c", code, start], env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for _ in range(2)]
        outs = [p.communicate(timeout=120) for p in procs]
        for p, (_, err) in zip(procs, outs, strict=True):
            assert p.returncode == 0, err[-2000:]
        ids = {out.strip() for out, _ in outs}
        assert len(ids) == 1, ids
        uri = f"sqlite:///{tmp_path}/mlruns{attempt}/mlflow.db"
        env["MLFLOW_TRACKING_URI"] = uri


def test_a_run_left_running_by_a_dead_process_is_marked_killed_by_the_next(tmp_path,
                                                                          monkeypatch):
    """kill -9 leaves a run RUNNING; the next logger of its experiment marks it KILLED
    (runs of live processes, other hosts, or without the process tags are left alone)."""
    import socket

    import mlflow

    from safepred.tracking import HOST_TAG, PID_TAG, experiment_id, make_logger

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlruns/mlflow.db")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    host = socket.gethostname()
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlruns/mlflow.db")
    exp = experiment_id("donkey")
    runs = {name: client.create_run(exp, tags=tags).info.run_id for name, tags in {
        "dead": {PID_TAG: str(dead.pid), HOST_TAG: host},
        "alive": {PID_TAG: str(os.getpid()), HOST_TAG: host},
        "elsewhere": {PID_TAG: str(dead.pid), HOST_TAG: host + "-other"},
        "untagged": {}}.items()}
    logger = make_logger("donkey", {"system": "donkey"}, run_name="donkey-cnn-seed0")
    status = {n: client.get_run(r).info.status for n, r in runs.items()}
    assert status == {"dead": "KILLED", "alive": "RUNNING", "elsewhere": "RUNNING",
                      "untagged": "RUNNING"}
    mine = client.get_run(logger.run_id)
    assert mine.data.tags[PID_TAG] == str(os.getpid())
    assert mine.info.run_name == "donkey-cnn-seed0"


def test_a_version_whose_registration_never_finished_is_tagged_orphan(tmp_path, monkeypatch):
    import mlflow

    from safepred.registry import mark_orphans
    from safepred.tracking import experiment_id

    uri = f"sqlite:///{tmp_path}/mlruns/mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    client = mlflow.MlflowClient(uri)
    exp = experiment_id("donkey")
    client.create_registered_model("safepred-donkey")
    done, died, running = (client.create_run(exp).info.run_id for _ in range(3))
    for run in (done, died):
        client.set_terminated(run, "FINISHED" if run == done else "KILLED")
    versions = {r: client.create_model_version("safepred-donkey", f"runs:/{r}/model", r).version
                for r in (done, died, running)}
    client.set_model_version_tag("safepred-donkey", versions[done], "promoted", "false")
    assert mark_orphans(client, "safepred-donkey") == [str(versions[died])]
    tags = client.get_model_version("safepred-donkey", versions[died]).tags
    assert tags["orphan"] == "true"
    assert "orphan" not in client.get_model_version("safepred-donkey", versions[running]).tags
