"""MLflow locations: a sqlite store under ``mlruns/`` (MLflow 3 refuses a plain ``./mlruns``).

``MLFLOW_TRACKING_URI`` overrides the default ``sqlite:///mlruns/mlflow.db``; artifacts go to
``mlruns/artifacts``. Compare runs with
``mlflow ui --backend-store-uri sqlite:///mlruns/mlflow.db``.
"""

from __future__ import annotations

import os
from pathlib import Path

DEFAULT_URI = "sqlite:///mlruns/mlflow.db"


def tracking_uri() -> str:
    """The tracking URI in force (creating the ``mlruns/`` folder for the default)."""
    uri = os.environ.get("MLFLOW_TRACKING_URI", DEFAULT_URI)
    if uri.startswith("sqlite:///"):
        Path(uri.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
    return uri


def artifact_location() -> str:
    """Where new experiments keep their artifacts (beside the sqlite store)."""
    uri = tracking_uri()
    base = Path(uri.removeprefix("sqlite:///")).parent if uri.startswith("sqlite:///") \
        else Path("mlruns")
    return (base / "artifacts").resolve().as_uri()


def make_logger(experiment: str, tags: dict[str, str] | None = None, run_name: str | None = None):
    """A ``RunLogger`` on the project store, creating the experiment with its artifact root."""
    import mlflow

    uri = tracking_uri()
    client = mlflow.MlflowClient(uri)
    if client.get_experiment_by_name(experiment) is None:
        client.create_experiment(experiment, artifact_location=artifact_location())
    return _run_logger_class()(experiment_name=experiment, tracking_uri=uri, tags=tags,
                               run_name=run_name, log_model=False)


def _run_logger_class():
    from lightning.pytorch.loggers import MLFlowLogger
    from lightning.pytorch.utilities import rank_zero_only

    class RunLogger(MLFlowLogger):
        """An MLFlowLogger whose run spans the whole fit. Each trainer (one per stage, then
        the test) would end the run when it finishes, so a fit killed later would read
        FINISHED; here trainers leave it open and ``close`` ends it once, with the fit's
        real outcome (FINISHED, FAILED or KILLED)."""

        def finalize(self, status: str = "success") -> None:
            pass

        @rank_zero_only
        def close(self, status: str) -> None:
            if self._initialized:
                self.experiment.set_terminated(self.run_id, status)

    return RunLogger


def pip_requirements() -> list[str]:
    """Explicit requirements for logged models (inference costs ~9 s and drops ``+cpu``)."""
    from importlib.metadata import version

    pins = ["torch", "mlflow", "numpy", "netcal", "lightning", "pandas"]
    return [f"{p}=={version(p)}" for p in pins] + ["safepred"]


def _signature(example: dict, output):
    """The outputs' schema only. The inputs are checked by the monitor itself (uint8 or
    float frames in [0, 1], finite actions of any float dtype, shapes), whose errors are
    one line; MLflow's own input check would refuse valid float frames and print the
    whole input on any mismatch. The logged input example documents the inputs."""
    from mlflow.models import ModelSignature, infer_signature

    return ModelSignature(inputs=None, outputs=infer_signature(example, output).outputs)


def log_monitor(monitor, run_id: str, system: str, alias: str = "champion",
                example: dict | None = None) -> str:
    """Log the monitor as one pyfunc model in ``run_id`` and register it as
    ``safepred-<system>`` with ``alias``. Returns the model URI with the alias."""
    import tempfile

    import mlflow

    from safepred import pyfunc_model
    from safepred.pyfunc_model import SafepredModel

    mlflow.set_tracking_uri(tracking_uri())
    name = f"safepred-{system}"
    with tempfile.TemporaryDirectory() as tmp:
        path = monitor.save(Path(tmp) / "monitor.pt")
        model = SafepredModel()
        model.monitor = monitor
        output = model.predict(None, example) if example is not None else None
        signature = _signature(example, output) if example is not None else None
        with mlflow.start_run(run_id=run_id):
            info = mlflow.pyfunc.log_model(
                name="model", python_model=pyfunc_model.__file__,
                artifacts={"monitor": str(path)},
                signature=signature, input_example=example,
                pip_requirements=pip_requirements(), registered_model_name=name)
    client = mlflow.MlflowClient(tracking_uri())
    version = info.registered_model_version
    client.set_registered_model_alias(name, alias, version)
    return f"models:/{name}@{alias}"


def load(uri: str):
    """A registered or logged model (``models:/safepred-donkey@champion``, ``runs:/...``) or
    a saved monitor file, as a ``SafetyMonitor``."""
    from safepred.errors import DataError
    from safepred.monitor import SafetyMonitor

    if Path(uri).is_file():
        return SafetyMonitor.load(uri)
    if not uri.startswith(("models:/", "runs:/", "mlflow-artifacts:/")):
        raise DataError(f"{uri} is neither a monitor file nor a models:/ or runs:/ URI")
    import mlflow.pyfunc

    uri_store = os.environ.get("MLFLOW_TRACKING_URI", DEFAULT_URI)
    if uri_store.startswith("sqlite:///") and not Path(uri_store[10:]).is_file():
        # opening it would create an empty store wherever this runs
        raise DataError(f"no MLflow store at {uri_store[10:]} to load {uri} from; run from "
                        "the folder of your fits or set MLFLOW_TRACKING_URI")
    mlflow.set_tracking_uri(tracking_uri())
    return mlflow.pyfunc.load_model(uri).unwrap_python_model().monitor
