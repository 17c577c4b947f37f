"""The registered model carries its own code: a wheel of the source that fitted it, named
by its requirements, so an environment built from it never resolves safepred elsewhere;
safepred's own loader reads it as data, checked against the SHA-256 the registry keeps."""

import zipfile
from pathlib import Path
from urllib.parse import urlparse
from urllib.request import url2pathname

import mlflow
import pytest

import safepred


def test_the_registered_model_ships_a_wheel_of_its_code(fitted_model):
    client = mlflow.MlflowClient(fitted_model.store)  # this store, whatever MLflow last set
    v = client.get_model_version_by_alias("safepred-donkey", "champion")
    location = urlparse(client.get_model_version_download_uri("safepred-donkey", v.version))
    local = Path(url2pathname(location.path))
    requirements = (local / "requirements.txt").read_text().split()
    own = [r for r in requirements if "safepred" in r]
    assert own == [f"artifacts/safepred-{safepred.__version__}-py3-none-any.whl"], requirements
    assert all("==" in r for r in requirements if r not in own)  # every library pinned
    with zipfile.ZipFile(local / own[0]) as wheel:
        shipped = wheel.read("safepred/monitor.py")
    assert shipped == (Path(safepred.__file__).parent / "monitor.py").read_bytes()


def _stored_model_dirs(fitted_model) -> list[Path]:
    """The folders of the store that hold a logged model's files (MLmodel beside
    pyfunc_model.py)."""
    return [p.parent for p in (fitted_model.root / "mlruns").rglob("MLmodel")
            if (p.parent / "artifacts" / "monitor.pt").is_file()]


def test_loading_a_registered_model_runs_no_code_from_its_folder(fitted_model, monkeypatch,
                                                                  tmp_path):
    """Code appended to the stored pyfunc_model.py runs under MLflow's own loader (which
    the docs say) but never under safepred.load or SafetyPart."""
    from safepred.integrations.donkeycar import SafetyPart

    monkeypatch.setenv("MLFLOW_TRACKING_URI", fitted_model.store)
    marker = tmp_path / "ran"
    files = [d / "pyfunc_model.py" for d in _stored_model_dirs(fitted_model)
             if (d / "pyfunc_model.py").is_file()]
    assert files
    saved = {f: f.read_text() for f in files}
    try:
        for f in files:
            f.write_text(saved[f] + f"\nopen({str(marker)!r}, 'w').write('ran')\n")
        monitor = safepred.load("models:/safepred-donkey@champion")
        SafetyPart("models:/safepred-donkey@champion")
        assert not marker.exists(), "safepred.load ran code from the model's folder"
        assert monitor.horizons == fitted_model.monitor.horizons
    finally:
        for f, text in saved.items():
            f.write_text(text)


def test_an_edited_registered_monitor_file_is_refused_in_one_line(fitted_model, monkeypatch):
    """A flipped byte or a re-saved monitor.pt in the artifact store: its SHA-256 differs
    from the one the registry recorded at registration."""
    from safepred.errors import DataError

    monkeypatch.setenv("MLFLOW_TRACKING_URI", fitted_model.store)
    files = [d / "artifacts" / "monitor.pt" for d in _stored_model_dirs(fitted_model)]
    saved = {f: f.read_bytes() for f in files}
    client = mlflow.MlflowClient(fitted_model.store)
    version = client.get_model_version_by_alias("safepred-donkey", "champion")
    assert len(version.tags["monitor_sha256"]) == 64
    try:
        for f in files:  # a whole, valid monitor file, but not the registered one
            safepred.monitor.SafetyMonitor.load(f).save(f)
            f.write_bytes(f.read_bytes() + b"\0")
        with pytest.raises(DataError, match="differs from the SHA-256 that the registry "
                                            "recorded") as err:
            safepred.load("models:/safepred-donkey@champion")
        assert "\n" not in str(err.value)
    finally:
        for f, data in saved.items():
            f.write_bytes(data)
    assert safepred.load("models:/safepred-donkey@champion").horizons
    # no checksum recorded anywhere (as a model registered before them): refused
    mlmodels = [d / "MLmodel" for d in _stored_model_dirs(fitted_model)]
    texts = {f: f.read_text() for f in mlmodels}
    try:
        client.delete_model_version_tag("safepred-donkey", version.version, "monitor_sha256")
        for f, text in texts.items():
            f.write_text(text.replace("monitor_sha256", "other_key"))
        with pytest.raises(DataError, match="carries no SHA-256 of its monitor file"):
            safepred.load("models:/safepred-donkey@champion")
        assert safepred.load("models:/safepred-donkey@champion", verify=False).horizons
    finally:
        client.set_model_version_tag("safepred-donkey", version.version, "monitor_sha256",
                                     version.tags["monitor_sha256"])
        for f, text in texts.items():
            f.write_text(text)


@pytest.mark.parametrize("uri, says", [
    ("models:/safepred-donkey@nope", "safepred-donkey has no alias 'nope'; it has versions"),
    ("models:/safepred-donkey/99", "safepred-donkey has no version '99'"),
    ("models:/safepred-nothing@champion", "no registered model named 'safepred-nothing'")])
def test_a_missing_model_alias_or_version_is_one_line_in_every_command(fitted_model, uri, says,
                                                                        monkeypatch, capsys,
                                                                        tmp_path):
    from safepred.errors import DataError
    from safepred.export import main as export_main
    from safepred.predict import main as predict_main
    from safepred.replay import main as replay_main

    monkeypatch.setenv("MLFLOW_TRACKING_URI", fitted_model.store)
    with pytest.raises(DataError, match=says):
        safepred.load(uri)
    assert export_main(["--model_uri", uri, "--out", str(tmp_path / "b")]) == 2
    tub = tmp_path / "tub"
    tub.mkdir()
    assert predict_main(["--model", uri, "--tub", str(tub), "--out",
                         str(tmp_path / "p.csv")]) == 2
    assert replay_main(["--config", "conf/donkey.yaml", "--model_uri", uri, "--out",
                        str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err.count(says) == 3 and "Traceback" not in err
