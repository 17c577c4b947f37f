"""``mlflow models serve`` on a registered model, driven over HTTP as the README documents:
rows for a good request, the Python API's one-line message for a malformed one."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import mlflow
import numpy as np
import pytest

from safepred.errors import DataError


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _post(port: int, body: dict) -> tuple[int, dict]:
    req = urllib.request.Request(f"http://127.0.0.1:{port}/invocations",
                                 data=json.dumps(body).encode(),
                                 headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


@pytest.mark.slow  # ~30 s: the server starts in its own process
def test_the_served_model_answers_a_window_and_refuses_bad_ones_in_one_line(fitted_model,
                                                                            monkeypatch):
    uri = "models:/safepred-donkey@champion"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", fitted_model.store)
    mon = fitted_model.monitor
    m, s = mon.window, mon.image_size
    ep = fitted_model.fresh.load(0)
    # the README's request: one window of the last m frames (uint8 as integers) and actions
    window = {"images": np.asarray(ep.images)[None, :m].tolist(),
              "actions": np.asarray(ep.actions)[None, :m].tolist()}
    bad = {
        "wrong shape": {"images": np.zeros((1, m, s // 2, s // 2, 3), int).tolist(),
                        "actions": window["actions"]},
        "missing key": {"images": window["images"]},
        "empty batch": {"images": [], "actions": []},
        "a number": {"images": 5, "actions": window["actions"]},
        "null": {"images": None, "actions": window["actions"]},
        "an object": {"images": {}, "actions": window["actions"]},
    }
    before = mlflow.get_tracking_uri()
    mlflow.set_tracking_uri(fitted_model.store)  # MLflow keeps the last store set process-wide
    try:
        local = mlflow.pyfunc.load_model(uri)
    finally:
        mlflow.set_tracking_uri(before)
    expected = {}
    for name, body in bad.items():
        with pytest.raises(DataError) as err:
            local.predict({k: np.asarray(v) for k, v in body.items()})
        expected[name] = str(err.value)
    port = _free_port()
    # the store named here, not os.environ's: mlflow.set_tracking_uri(before) above also
    # wrote MLFLOW_TRACKING_URI into os.environ, so after a test that fitted into a store
    # of its own the server would serve that store's champion
    env = dict(os.environ, MLFLOW_TRACKING_URI=fitted_model.store,
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    server = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "models", "serve", "-m", uri, "--env-manager", "local",
         "-h", "127.0.0.1", "-p", str(port)], env=env, stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.time() + 180
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/ping", timeout=2):
                    break
            except OSError:
                assert server.poll() is None, server.stderr.read()[-2000:]
                assert time.time() < deadline, "the server never answered /ping"
                time.sleep(0.5)
        status, body = _post(port, {"inputs": window})
        assert status == 200, body
        rows = body["predictions"]
        assert [r["horizon"] for r in rows] == mon.horizons
        want = local.predict({k: np.asarray(v) for k, v in window.items()})
        assert np.allclose([r["p_safe"] for r in rows], want.p_safe, atol=1e-6)
        assert all(r["lower"] <= r["p_safe"] <= r["upper"] for r in rows)
        for name, req in bad.items():
            status, body = _post(port, {"inputs": req})
            assert status == 400, (name, body)
            assert body["message"] == expected[name], (name, body["message"][:300])
            assert "stack_trace" not in body and "Traceback" not in json.dumps(body)
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)
    assert server.returncode is not None
