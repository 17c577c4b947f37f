import csv
import json

import numpy as np
import pytest

from safepred.models.predictors import MonolithicCNN
from safepred.monitor import SafetyMonitor
from safepred.predict import main
from safepred.systems.donkey.tub import TubWriter

INPUTS = ["cam/image_array", "user/angle", "user/throttle", "user/mode", "pos/cte"]
TYPES = ["image_array", "float", "float", "str", "float"]
WINDOW, HORIZONS, T = 3, [2, 4], 12


@pytest.fixture()
def monitor_file(tmp_path):
    import torch

    torch.manual_seed(0)
    mon = SafetyMonitor(MonolithicCNN(len(HORIZONS), 32, 2), HORIZONS, WINDOW, 32, 2)
    return mon.save(tmp_path / "monitor.pt")


def _tub(path, n=T):
    rng = np.random.default_rng(0)
    with TubWriter(path, INPUTS, TYPES) as tub:
        for i in range(n):
            tub.write({"cam/image_array": rng.integers(0, 255, (120, 160, 3), dtype=np.uint8),
                       "user/angle": 0.0, "user/throttle": 0.3, "user/mode": "user",
                       "pos/cte": 0.1 * i})
    return path


def test_predict_writes_one_row_per_full_window_and_scores_labels(monitor_file, tmp_path,
                                                                   capsys):
    tub = _tub(tmp_path / "tub")
    out = tmp_path / "pred.csv"
    code = main(["--model", str(monitor_file), "--tub", str(tub), "--out", str(out),
                 "--label.key", "pos/cte", "--label.threshold", "0.55", "--progress=false"])
    assert code == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == T - WINDOW + 1
    first, last = rows[0], rows[-1]
    assert float(first["lower_k2"]) <= float(first["p_safe_k2"]) <= float(first["upper_k2"])
    # frame t = 2: cte at t+4 = 0.6 > 0.55 is unsafe, at t+2 = 0.4 safe; no label past the end
    assert first["true_k2"] == "1" and first["true_k4"] == "0" and last["true_k4"] == ""
    printed = capsys.readouterr().out
    assert '"f1_k2"' in printed
    metrics = json.loads(printed[printed.index("{"):])
    assert metrics["episodes/drives"] == 1  # the tub, judged per drive as replay judges it
    assert printed.startswith("1 drives, the alarm as served per drive:")
    assert metrics["episodes/incidents_k4"] == 1  # its cte passes 0.55 once and stays
    assert not list(tmp_path.glob(".*.tmp"))


def test_predict_names_the_problem(monitor_file, tmp_path, capsys):
    assert main(["--model", str(monitor_file), "--tub", str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
    short = _tub(tmp_path / "short", n=WINDOW - 1)
    out = tmp_path / "p.csv"
    assert main(["--model", str(monitor_file), "--tub", str(short), "--out", str(out),
                 "--progress=false"]) == 2
    assert "full window" in capsys.readouterr().err and not out.exists()


def test_loading_from_a_missing_store_creates_nothing(tmp_path, monkeypatch):
    import safepred
    from safepred.errors import DataError

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    with pytest.raises(DataError, match="no MLflow store"):
        safepred.load("models:/safepred-donkey@champion")
    assert not (tmp_path / "mlruns").exists()


def test_the_monitor_replays_recorded_tubs_frame_by_frame(monitor_file, tmp_path, capsys):
    """``safepred replay --tub A B``: folders as predict takes them, a CSV per drive with
    the true future safety from the label source; none given is an error; a drive shorter
    than the window is named, and none long enough is an error, not an empty result."""
    from safepred.replay import main as replay

    tubs = [str(_tub(tmp_path / "tub_a")), str(_tub(tmp_path / "tub_b"))]
    out = tmp_path / "replay"
    code = replay(["--model_uri", str(monitor_file), "--tub", *tubs, "--label.key", "pos/cte",
                   "--label.threshold", "0.55", "--out", str(out), "--figures", "1",
                   "--log", "false", "--progress", "false"])
    assert code == 0, capsys.readouterr().err
    printed = capsys.readouterr().out
    metrics = json.loads(printed[printed.index("{"):])
    assert metrics["episodes/drives"] == 2  # and the served alarm per drive beside windows
    assert "| any | " in printed[:printed.index("{")]  # printed as a table first
    assert {"episodes/warned_any", "episodes/interrupted_k4",
            "episodes/nuisance_per_1000_k2"} <= set(metrics)
    assert "episodes/lead_median_seconds_k2" not in metrics  # a tub's frame rate: unknown
    csvs = sorted(out.glob("*.csv"))
    assert [c.name.split("-")[0] for c in csvs] == ["tub_a", "tub_b"]
    rows = list(csv.DictReader(csvs[0].open()))
    assert len(rows) == T - WINDOW + 1
    # frame t = 2: cte at t+2 = 0.4 is safe, at t+4 = 0.6 unsafe (as in predict)
    assert rows[0]["true_k2"] == "1" and rows[0]["true_k4"] == "0"
    assert replay(["--model_uri", str(monitor_file), "--tub", *tubs, "--log", "false"]) == 2
    assert "--label.key" in capsys.readouterr().err
    short = str(_tub(tmp_path / "tub_short", n=1))
    args = ["--model_uri", str(monitor_file), "--label.key", "pos/cte", "--label.threshold",
            "0.55", "--out", str(tmp_path / "r2"), "--log", "false", "--progress", "false"]
    capsys.readouterr()
    assert replay([*args, "--tub", short, tubs[0]]) == 0
    assert "shorter than the model's window of 3 frames" in capsys.readouterr().out
    assert replay([*args, "--tub", short]) == 2
    assert "no drive is as long as the model's window" in capsys.readouterr().err
    assert replay([*args, "--tub", *tubs, "--oracle", "true"]) == 2  # tubs: no true state
    assert "--oracle reads the simulator's true states" in capsys.readouterr().err
