"""The Ray executor on a simulated two-node cluster (``ray.cluster_utils.Cluster``) with an
MLflow tracking server on 127.0.0.1: collection, sweep and audit draws (slow; they need
``pip install safepred[ray]``)."""

import math
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from safepred.errors import ConfigError
from tests.conftest import tiny_config
from tests.test_collect import _episode_bytes


def test_an_unknown_executor_gets_one_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="collect.executor must be one of"):
        tiny_config(tmp_path, executor="slurm")


def test_ray_is_not_imported_unless_asked_for():
    code = ("import sys, safepred.sweep, safepred.collection, safepred.fit; "
            "print('ray' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


@pytest.fixture(scope="module")
def cluster():
    """A head node and a second node of one CPU each, in this machine's processes (the
    tests that use it are skipped without ``pip install safepred[ray]``)."""
    ray = pytest.importorskip("ray", reason="the Ray tests need pip install safepred[ray]")
    from ray.cluster_utils import Cluster

    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    c.add_node(num_cpus=1)
    c.wait_for_nodes()
    yield c
    ray.shutdown()
    c.shutdown()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def tracking_server(tmp_path_factory):
    """``mlflow server`` on 127.0.0.1 with a sqlite backend and served artifacts: what
    every worker reaches over HTTP (docs/cluster.md)."""
    root = tmp_path_factory.mktemp("server")
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(port),
         "--backend-store-uri", f"sqlite:///{root}/mlflow.db", "--serve-artifacts",
         "--artifacts-destination", str(root / "artifacts"), "--workers", "1"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    uri = f"http://127.0.0.1:{port}"
    for _ in range(120):
        try:
            urllib.request.urlopen(f"{uri}/health", timeout=1)
            break
        except OSError:
            time.sleep(0.5)
    else:
        proc.kill()
        pytest.fail("mlflow server did not start")
    yield uri
    proc.terminate()
    proc.wait(30)


@pytest.mark.slow
def test_a_ray_collection_holds_the_local_ones_episodes_to_the_byte(tmp_path, cluster):
    overrides = dict(episodes=14, eval_episodes=6, eval_max_steps=15)
    local = tiny_config(tmp_path / "local", **overrides)
    spread = tiny_config(tmp_path / "ray", executor="ray", ray_address=cluster.address,
                         **overrides)
    from safepred.collection import collect

    a, b = collect(local), collect(spread)
    ba, bb = _episode_bytes(a), _episode_bytes(b)
    assert len(b) == 20 and ba.keys() == bb.keys()
    assert all(ba[k] == bb[k] for k in ba)
    b.verify()  # the seal and checksums the driver wrote over the workers' files
    import ray

    nodes = {n["NodeID"] for n in ray.nodes() if n["Alive"]}
    assert len(nodes) == 2


def _tiny_sweep(tmp_path, root: str) -> list[str]:
    import yaml

    from tests.test_fit import TINY

    conf = dict(TINY, collect=dict(TINY["collect"], root=str(tmp_path / root)),
                model={"predictor": {"class_path": "safepred.models.MonolithicSequence"}})
    path = tmp_path / f"{root}.yaml"
    path.write_text(yaml.safe_dump(conf))
    return ["--config", str(path), "--variants", "[cnn,lstm]", "--seeds", "2",
            "--model.predictor.init_args.hidden=8", "--name", "tiny"]


def _metrics(uri: str) -> dict[tuple[str, str], dict[str, float]]:
    """The finished children's cal and test metrics by (variant, seed)."""
    import mlflow

    client = mlflow.MlflowClient(uri)
    exp = client.get_experiment_by_name("donkey-sweeps")
    runs = client.search_runs([exp.experiment_id], "tags.sweep = 'tiny'")
    out = {}
    for r in runs:
        if r.info.status == "FINISHED":
            key = (r.data.tags["variant"], r.data.tags["seed"])
            assert key not in out, f"{key} finished twice"
            out[key] = {k: v for k, v in r.data.metrics.items()
                        if k.startswith(("cal/", "test/"))}
    return out


def _kill_first_child(uri: str, killed: list) -> None:
    """Kill (SIGKILL) the Ray worker of the first child run seen RUNNING: a worker that
    dies in the middle of a fit."""
    import signal

    import mlflow

    client = mlflow.MlflowClient(uri)
    deadline = time.time() + 600
    while time.time() < deadline and not killed:
        exp = client.get_experiment_by_name("donkey-sweeps")
        if exp is not None:
            for r in client.search_runs([exp.experiment_id], "attributes.status = 'RUNNING'"):
                pid = r.data.tags.get("safepred.pid", "")
                if "variant" in r.data.tags and pid.isdigit():
                    time.sleep(1.0)  # inside the fit, past its first steps
                    os.kill(int(pid), signal.SIGKILL)
                    killed.append(r.info.run_id)
                    return
        time.sleep(0.2)


@pytest.mark.slow
def test_a_sweep_on_ray_gives_the_sequential_children_and_survives_a_dead_worker(
        tmp_path, cluster, tracking_server, monkeypatch, capsys):
    """2 variants x 2 seeds on the two-node cluster, tracked by the MLflow server: the same
    cal and test metrics per child as the sequential sweep and the same champion; a worker
    killed mid-fit is retried, its run marked KILLED, and no child finishes twice."""
    import threading

    import mlflow
    import torch

    from safepred import sweep as sweep_module

    local_uri = f"sqlite:///{tmp_path}/mlruns/mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", local_uri)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # each child on one thread, as on the nodes' one-CPU workers
    try:
        sequential = sweep_module.sweep(_tiny_sweep(tmp_path, "sequential"))
    finally:
        torch.set_num_threads(threads)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", tracking_server)
    killed: list[str] = []
    killer = threading.Thread(target=_kill_first_child, args=(tracking_server, killed))
    killer.start()
    spread = sweep_module.sweep([*_tiny_sweep(tmp_path, "spread"), "--executor", "ray",
                                 "--ray.address", cluster.address])
    killer.join()
    printed = capsys.readouterr().out
    assert killed, "no child run was seen RUNNING"
    assert ": failed (" not in printed and printed.count(": finished") == 4
    client = mlflow.MlflowClient(tracking_server)
    assert client.get_run(killed[0]).info.status == "KILLED"
    a, b = _metrics(local_uri), _metrics(tracking_server)
    assert a.keys() == b.keys() and len(a) == 4
    for key in a:
        assert a[key].keys() == b[key].keys()
        assert all(a[key][m] == b[key][m] or math.isnan(a[key][m]) and math.isnan(b[key][m])
                   for m in a[key]), key  # to the last digit (NaN: a one-class split)
    assert spread["ranking"] == sequential["ranking"]
    assert spread["chosen"] == sequential["chosen"]
    assert not client.search_registered_models()  # a sweep's children register nothing
    # a finished child is not fitted again
    again = sweep_module.sweep([*_tiny_sweep(tmp_path, "spread"), "--executor", "ray",
                                "--ray.address", cluster.address])
    assert capsys.readouterr().out.count("finished before, reused") == 4
    assert again["chosen"] == spread["chosen"]


@pytest.mark.slow
def test_the_repeated_draw_audit_on_ray_gives_the_local_rows(cluster):
    """Each draw a Ray task (``benchmarks/coverage.py --executor ray``): every row, every
    bin, band and draw, equals the local audit's."""
    import json

    from safepred.calibration.calibrators import CalibrationConfig
    from safepred.calibration.postprocess import ConformalConfig
    from tests.test_benchmarks import _pool, repeated_draws

    args = ([5], {"cal": 60, "val": 100, "test": 40}, CalibrationConfig(),
            ConformalConfig(m=50, n=100), 4, 3)
    local = repeated_draws(_pool(), *args)
    spread = repeated_draws(_pool(), *args, executor="ray", ray_address=cluster.address)
    assert len(local["draws"]) == 4
    assert json.dumps(local, sort_keys=True, default=float) == \
        json.dumps(spread, sort_keys=True, default=float)


@pytest.mark.slow
def test_the_shift_benchmark_on_ray_gives_the_local_rows(cluster, fitted_model, tmp_path):
    """Each condition a Ray task (``benchmarks/shift.py --executor ray``), the registered
    model loaded on the worker from the tracking store: the same rows as scored here."""
    import json

    env = dict(os.environ, MLFLOW_TRACKING_URI=fitted_model.store)
    script = str(Path(__file__).resolve().parents[1] / "benchmarks" / "shift.py")
    rows = {}
    for executor in ("local", "ray"):  # each in a process of its own, as a user runs it
        out = tmp_path / f"{executor}.json"
        subprocess.run([
            sys.executable, script, "--config", "tiny.yaml",
            "--model", "models:/safepred-donkey@champion",
            "--episodes", "3", "--families", "blur", "shift", "--severities", "1",
            "--out", str(out), "--figure", str(tmp_path / f"{executor}.png"),
            "--executor", executor, "--ray_address", cluster.address],
            cwd=fitted_model.root, env=env, check=True, capture_output=True)
        rows[executor] = out.read_text()  # as text: NaN == NaN there
    assert len(json.loads(rows["local"])["rows"]) == 4 * 2 and rows["local"] == rows["ray"]
