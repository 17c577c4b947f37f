"""The registered model carries its own code: a wheel of the source that fitted it, named
by its requirements, so an environment built from it never resolves safepred elsewhere."""

import zipfile
from pathlib import Path
from urllib.parse import urlparse
from urllib.request import url2pathname

import mlflow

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
