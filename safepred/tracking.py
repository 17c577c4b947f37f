"""MLflow locations: a sqlite store under ``mlruns/`` (MLflow 3 refuses a plain ``./mlruns``).

``MLFLOW_TRACKING_URI`` overrides the default ``sqlite:///mlruns/mlflow.db``; artifacts go to
``mlruns/artifacts``. Compare runs with
``mlflow ui --backend-store-uri sqlite:///mlruns/mlflow.db``.
"""

from __future__ import annotations

import os
import socket
import tempfile
from pathlib import Path

from filelock import FileLock

# mlflow is imported inside the functions that reach the store (a second at import)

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


def experiment_id(experiment: str) -> str:
    """The id of ``experiment`` in the project store, created (with its artifact root) if
    need be. A file lock spans the store's first creation and the experiment's: MLflow
    creates a new sqlite store's tables on first use, and two first fits started together
    would both try ('table ... already exists'), or both create the experiment."""
    import mlflow

    uri = tracking_uri()
    lock = Path(uri.removeprefix("sqlite:///") + ".lock") if uri.startswith("sqlite:///") \
        else Path(tempfile.gettempdir()) / "safepred-mlflow.lock"
    with FileLock(str(lock), timeout=300):
        client = mlflow.MlflowClient(uri)
        found = client.get_experiment_by_name(experiment)
        if found is not None:
            return found.experiment_id
        return client.create_experiment(experiment, artifact_location=artifact_location())


#: the tags that say which process owns a run (a run still RUNNING whose process is gone
#: was killed: ``close_dead_runs``)
PID_TAG, HOST_TAG = "safepred.pid", "safepred.host"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: it exists
        return True
    return True


def close_dead_runs(experiment: str) -> list[str]:
    """Mark KILLED every run of ``experiment`` left RUNNING by a process of this host that
    no longer exists (kill -9, a full disk, a lost session); returns their ids. Runs of
    other hosts, of live processes and runs without the process tags are left alone."""
    import mlflow

    client = mlflow.MlflowClient(tracking_uri())
    found = client.get_experiment_by_name(experiment)
    if found is None:
        return []
    host, closed = socket.gethostname(), []
    for run in client.search_runs([found.experiment_id], "attributes.status = 'RUNNING'"):
        tags = run.data.tags
        pid = tags.get(PID_TAG, "")
        if tags.get(HOST_TAG) == host and pid.isdigit() and not _alive(int(pid)):
            client.set_tag(run.info.run_id, "killed", "its process ended without closing "
                           "it; marked by the next fit")
            client.set_terminated(run.info.run_id, "KILLED")
            closed.append(run.info.run_id)
    return closed


def make_logger(experiment: str, tags: dict[str, str] | None = None, run_name: str | None = None):
    """A ``RunLogger`` on the project store, creating the experiment with its artifact root;
    runs of this experiment that a dead process left RUNNING are marked KILLED first."""
    experiment_id(experiment)
    for run_id in close_dead_runs(experiment):
        print(f"[safepred] run {run_id} of {experiment} was left RUNNING by a process that "
              "is gone: marked KILLED", flush=True)
    tags = {**(tags or {}), PID_TAG: str(os.getpid()), HOST_TAG: socket.gethostname()}
    return _run_logger_class()(experiment_name=experiment, tracking_uri=tracking_uri(),
                               tags=tags, run_name=run_name, log_model=False)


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


def fit_logger(given, experiment: str, tags: dict[str, str]):
    """The fit's logger: ``given`` (the config's own ``trainer.logger``) when it sets one,
    else a run on the project store named after the system, model or variant and seed."""
    if given not in (None, True):
        return given
    what = tags.get("variant") or tags.get("model", "model")
    return make_logger(experiment, tags, run_name=f"{tags.get('system', experiment)}-{what}"
                                                  f"-seed{tags.get('seed')}")


def close_run(logger, status: str) -> bool:
    """End the fit's MLflow run once, with its outcome (other loggers end on their own);
    False when the store refused (a failure to record the end never hides its cause)."""
    # Lightning is imported here only: a served model reads this module through the registry
    from lightning.pytorch.loggers import MLFlowLogger

    if isinstance(logger, MLFlowLogger) and hasattr(logger, "close"):
        try:
            logger.close(status)
        except Exception:
            return False
    return True

