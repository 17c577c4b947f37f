"""The model registry: log a fitted monitor as one pyfunc model, register it, promote it
to ``champion`` when it wins (``selection``), and load it back as a ``SafetyMonitor``."""

from __future__ import annotations

# mlflow is imported inside the functions that reach the store: it costs a second at
# import, which every command that only parses, collects or scores would pay
import os
import shutil
import subprocess
import sys
import tempfile
from importlib import metadata
from pathlib import Path
from urllib.parse import urlparse
from urllib.request import url2pathname

import yaml
from filelock import FileLock

import safepred
from safepred import __version__
from safepred.card import model_card
from safepred.errors import DataError
from safepred.keys import digest, source_digest
from safepred.monitor import SafetyMonitor
from safepred.runtime import sha256
from safepred.selection import beats, selection_score
from safepred.tracking import DEFAULT_URI, tracking_uri


def pip_requirements(wheel: Path | None = None) -> list[str]:
    """Explicit requirements for logged models (inference costs ~9 s and drops ``+cpu``):
    the pinned libraries and safepred itself as the wheel logged with the model
    (``code_wheel``), so an environment built from the model never takes a package named
    safepred from a public index; without a wheel, the exact version."""
    pins = ["torch", "mlflow", "numpy", "netcal", "lightning", "pandas"]
    own = f"artifacts/{wheel.name}" if wheel is not None else \
        f"safepred=={safepred.__version__}"
    return [f"{p}=={metadata.version(p)}" for p in pins] + [own]


def code_wheel() -> Path | None:
    """A wheel of the safepred source this process runs, logged with every model (its
    code travels with it). Built once per state of the source (a hash of its files) and
    kept under ``$SAFEPRED_CACHE`` (default ``~/.cache/safepred``)/wheels; None when
    safepred does not run from a source tree or the wheel cannot be built."""
    root = Path(safepred.__file__).resolve().parents[1]
    if not (root / "pyproject.toml").is_file():
        return None
    # the code (the stage cache's own source key) and what else goes into the wheel
    shipped = [root / "pyproject.toml", *sorted((root / "safepred").rglob("*.yaml"))]
    key = digest([source_digest("safepred"), *(p.read_text() for p in shipped)])
    cache = Path(os.environ.get("SAFEPRED_CACHE", Path.home() / ".cache" / "safepred"))
    folder = cache / "wheels" / key
    folder.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(folder) + ".lock"):
        found = sorted(folder.glob("safepred-*.whl"))
        if found:
            return found[0]
        tmp = folder.with_name(f"{folder.name}.tmp-{os.getpid()}")
        for isolation in (["--no-build-isolation"], []):  # offline first, then isolated
            shutil.rmtree(tmp, ignore_errors=True)
            done = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q",
                                   *isolation, "-w", str(tmp), str(root)],
                                  capture_output=True, timeout=600)
            if done.returncode == 0 and list(tmp.glob("safepred-*.whl")):
                os.replace(tmp, folder)
                return sorted(folder.glob("safepred-*.whl"))[0]
        shutil.rmtree(tmp, ignore_errors=True)
    return None


def _signature(example: dict, output):
    """The outputs' schema only. The inputs are checked by the monitor itself (uint8 or
    float frames in [0, 1], finite actions of any float dtype, shapes), whose errors are
    one line; MLflow's own input check would refuse valid float frames and print the
    whole input on any mismatch. The logged input example documents the inputs."""
    from mlflow.models import ModelSignature, infer_signature

    return ModelSignature(inputs=None, outputs=infer_signature(example, output).outputs)


def promote(client, name: str, version: str, run_id: str, mode: str = "compare",
            max_fpr: float | None = None) -> tuple[bool, str]:
    """Move ``champion`` to ``version`` only if it beats the current champion on the
    selection split of the same data (``mode``: ``compare``, ``force`` or ``never``); the
    comparison is recorded as tags on the version. Returns (promoted, why)."""
    run = client.get_run(run_id)
    mine = selection_score(run.data.metrics)
    try:
        current = client.get_model_version_by_alias(name, "champion")
    except Exception:  # no champion yet
        current = None
    if mode == "never":
        promoted, why = False, "promotion disabled (--champion=never)"
    elif mode == "force":
        promoted, why = True, "forced (--champion=force)"
    elif current is None:
        promoted = mine is not None
        why = "no champion yet" if promoted else \
            "no selection metrics (cal/*) to judge the model by"
    else:
        theirs_run = client.get_run(current.run_id)
        theirs = selection_score(theirs_run.data.metrics)
        same = theirs_run.data.tags.get("data_key") == run.data.tags.get("data_key")
        if mine is None or theirs is None:
            promoted, why = False, "no selection metrics (cal/*) on one of the two runs"
        elif not same:
            promoted, why = False, (f"champion v{current.version} was fitted on other data "
                                    "(data_key differs): not comparable; --champion=force "
                                    "replaces it")
        else:
            promoted = beats(mine, theirs, max_fpr)
            why = (f"cal F1 {mine[0]:.4f} / FPR {mine[1]:.4f} vs champion v{current.version} "
                   f"{theirs[0]:.4f} / {theirs[1]:.4f}: "
                   + ("better" if promoted else "not better, champion kept"))
    client.set_model_version_tag(name, version, "champion_decision", why)
    client.set_model_version_tag(name, version, "promoted", str(promoted).lower())
    if promoted:
        client.set_registered_model_alias(name, "champion", version)
    return promoted, why


def mark_orphans(client, name: str) -> list[str]:
    """Tag ``orphan`` the versions of ``name`` whose registration never finished (no
    champion decision: the process died between creating the version and its alias and
    tags) and whose run is no longer RUNNING; returns their versions. Their files are
    whole, but no fit vouches for them: the description says so."""
    found = []
    try:
        versions = client.search_model_versions(f"name = '{name}'")
    except Exception:  # no such registered model yet
        return found
    for v in versions:
        if "promoted" in v.tags or v.tags.get("orphan") == "true":
            continue
        try:
            status = client.get_run(v.run_id).info.status
        except Exception:
            status = "DELETED"
        if status != "RUNNING":
            client.set_model_version_tag(name, v.version, "orphan", "true")
            client.update_model_version(name, v.version, description=(
                "registration did not complete (its fit ended first): no alias, no champion "
                "decision; refit rather than deploy it"))
            found.append(str(v.version))
    return found


def _last_logged_model():
    """The model this process logged last, if the current store knows it (a process
    that logged into another store before, as the tests do, gets None)."""
    import mlflow

    try:
        return mlflow.last_logged_model()
    except Exception:
        return None


def _discard_partial(before) -> None:
    """Remove what a failed ``log_model`` left (a logged model whose files stopped half
    way, e.g. on a full disk), so nothing that reads as a model remains; best effort."""
    import mlflow

    model = _last_logged_model()
    if model is None or (before is not None and model.model_id == before.model_id):
        return
    location = urlparse(model.artifact_location)
    if location.scheme in ("", "file"):
        shutil.rmtree(url2pathname(location.path), ignore_errors=True)
    try:
        mlflow.MlflowClient(tracking_uri()).delete_logged_model(model.model_id)
    except Exception:  # the store may be the full disk itself
        pass


def log_monitor(monitor, run_id: str, system: str, alias: str = "challenger",
                example: dict | None = None, champion: str = "compare",
                max_fpr: float | None = None) -> str:
    """Log the monitor as one pyfunc model in ``run_id`` and register it as
    ``safepred-<system>`` with ``alias`` (``challenger``); ``champion`` moves to it only
    when it wins (``promote``). Returns the model URI with the alias."""
    import mlflow

    mlflow.set_tracking_uri(tracking_uri())
    name = f"safepred-{system}"
    for version in mark_orphans(mlflow.MlflowClient(tracking_uri()), name):
        print(f"[safepred] {name} v{version}: its registration never finished (the fit "
              "died); tagged orphan", flush=True)

    wheel = code_wheel()
    if wheel is None:
        print("[safepred] could not build a wheel of safepred's source: the model's "
              f"requirements name safepred=={__version__} instead", flush=True)

    # the models-from-code file, imported only to log a model: MLflow warns about its
    # class at import, which every command would print before it quiets the noise
    import safepred.pyfunc_model as pyfunc_model

    with tempfile.TemporaryDirectory() as tmp:
        path = monitor.save(Path(tmp) / "monitor.pt")
        checksum = sha256(path)
        model = pyfunc_model.SafepredModel()
        model.monitor = monitor
        output = model.predict(None, example) if example is not None else None
        signature = _signature(example, output) if example is not None else None
        before = _last_logged_model()
        try:
            with mlflow.start_run(run_id=run_id):
                info = mlflow.pyfunc.log_model(
                    name="model", python_model=pyfunc_model.__file__,
                    artifacts={"monitor": str(path), **({"code": str(wheel)} if wheel else {})},
                    signature=signature, input_example=example,
                    pip_requirements=pip_requirements(wheel), registered_model_name=name,
                    metadata={"safepred": {"monitor_sha256": checksum}})
        except BaseException:
            _discard_partial(before)
            raise
    client = mlflow.MlflowClient(tracking_uri())
    version = info.registered_model_version

    card = model_card(monitor, client.get_run(run_id), name, version)
    client.log_text(run_id, card, "model_card.md")
    client.update_model_version(name, version, description=card)
    # the checksum kept in the registry's own store, apart from the files it vouches for
    client.set_model_version_tag(name, version, "monitor_sha256", checksum)
    client.set_registered_model_alias(name, alias, version)
    promoted, why = promote(client, name, version, run_id, champion, max_fpr)
    print(f"[safepred] {name} v{version} registered as {alias}; champion: "
          f"{'moved to it' if promoted else 'unchanged'} ({why})")
    return f"models:/{name}@{alias}"


def _version(client, uri: str):
    """The registered version a ``models:/name@alias``, ``models:/name/version`` or
    ``models:/name/latest`` URI names (None for other URIs, a stage's among them).

    Raises:
        DataError: no such model, alias or version (one line, naming what there is).
    """
    if not uri.startswith("models:/"):
        return None
    rest = uri[len("models:/"):].strip("/")
    name, alias, number = rest, None, None
    if "@" in rest:
        name, alias = rest.split("@", 1)
    elif "/" in rest:
        name, number = rest.split("/", 1)
    else:
        return None  # a logged model's id (models:/m-...)
    try:
        versions = client.search_model_versions(f"name = '{name}'")
    except Exception as exc:  # the store itself: unreachable, refused, damaged
        raise DataError(f"could not ask {tracking_uri()} for {name}'s versions: "
                        f"{str(exc).splitlines()[0][:200]}") from None
    if not versions:
        raise DataError(f"no registered model named {name!r} in {tracking_uri()}; fit one "
                        "(python -m safepred.fit) or set MLFLOW_TRACKING_URI to the store "
                        "that holds it")
    if number == "latest":
        return max(versions, key=lambda v: int(v.version))
    if number is not None and not number.isdigit():
        return None  # a stage (models:/name/Production): MLflow resolves it
    try:
        if alias is not None:
            return client.get_model_version_by_alias(name, alias)
        return client.get_model_version(name, number)
    except Exception:
        aliases = sorted(f"@{a} (v{v.version})" for v in versions for a in v.aliases)
        what = f"alias {alias!r}" if alias is not None else f"version {number!r}"
        raise DataError(f"{name} has no {what}; it has versions "
                        f"{', '.join(sorted((str(v.version) for v in versions), key=int))}"
                        f"{' and aliases ' + ', '.join(aliases) if aliases else ''}") from None


def load(uri: str, verify: bool = True):
    """A registered or logged model (``models:/safepred-donkey@champion``, ``runs:/...``) or
    a saved monitor file, as a ``SafetyMonitor``. The registered files are read as data:
    the model's ``MLmodel`` (YAML) names the monitor file, whose SHA-256 must match the
    one recorded at registration (in the registry and in ``MLmodel``), and whose contents
    must match their own digest; no code stored with the model runs (MLflow's
    ``mlflow.pyfunc.load_model`` and serving run the stored ``pyfunc_model.py``).

    Raises:
        DataError: no such model, alias or version, no store, or a file that differs from
            its checksum.
    """
    import mlflow

    if Path(uri).is_file():
        return SafetyMonitor.load(uri, verify)
    if not uri.startswith(("models:/", "runs:/", "mlflow-artifacts:/")):
        raise DataError(f"{uri} is neither a monitor file nor a models:/ or runs:/ URI")

    uri_store = os.environ.get("MLFLOW_TRACKING_URI", DEFAULT_URI)
    if uri_store.startswith("sqlite:///") and not Path(uri_store[10:]).is_file():
        # opening it would create an empty store wherever this runs
        raise DataError(f"no MLflow store at {uri_store[10:]} to load {uri} from; run from "
                        "the folder of your fits or set MLFLOW_TRACKING_URI")
    mlflow.set_tracking_uri(tracking_uri())
    version = _version(mlflow.MlflowClient(tracking_uri()), uri)
    source = uri if version is None else f"models:/{version.name}/{version.version}"
    with tempfile.TemporaryDirectory() as tmp:
        try:
            local = Path(mlflow.artifacts.download_artifacts(artifact_uri=source, dst_path=tmp))
        except Exception as exc:
            raise DataError(f"could not read the model {uri}: {str(exc).splitlines()[0][:200]}"
                            ) from None
        try:
            spec = yaml.safe_load((local / "MLmodel").read_text())
            file = local / spec["flavors"]["python_function"]["artifacts"]["monitor"]["path"]
        except (OSError, KeyError, TypeError, yaml.YAMLError):
            raise DataError(f"{uri} is not a safepred model (its MLmodel names no monitor "
                            "file); load it with mlflow.pyfunc.load_model") from None
        actual = sha256(file)
        recorded = {"the registry": version.tags.get("monitor_sha256") if version else None,
                    "its MLmodel": ((spec.get("metadata") or {}).get("safepred") or {})
                    .get("monitor_sha256")}
        for where, want in recorded.items():
            if want is not None and want != actual:
                raise DataError(f"{uri}: artifacts/{file.name} differs from the SHA-256 that "
                                f"{where} recorded at registration (damaged or edited); "
                                "refit, or register the model again")
        if verify and recorded["its MLmodel"] is None and recorded["the registry"] is None:
            raise DataError(f"{uri} carries no SHA-256 of its monitor file (registered before "
                            "safepred recorded one); refit, or load it with verify=False "
                            "once you trust where it came from")
        return SafetyMonitor.load(file, verify)
