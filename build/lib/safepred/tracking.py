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
