"""Work spread over a Ray cluster: a sweep's child fits, a collection's episodes, an
audit's draws (``pip install safepred[ray]``; imported only when asked for).

``address`` is Ray's: ``auto`` joins the cluster this machine belongs to (``ray start`` or
``ray up`` started it), ``ray://host:10001`` reaches one from outside through Ray Client,
and None starts a Ray instance on this machine alone (or joins the one ``RAY_ADDRESS``
names). Every worker must import the same safepred (the cluster's image, or
``pip install`` on each node) and reach the same data root and tracking store: a shared
path for ``collect.root`` and an MLflow tracking server for ``MLFLOW_TRACKING_URI``
(docs/cluster.md). The tracking URI of this process travels with every task
(``TRAVELS``).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from safepred.errors import ConfigError

#: the executors a collection, a sweep and an audit may run on
EXECUTORS = ("local", "ray")


def check_executor(executor: str, key: str) -> None:
    """Refuse an executor that is neither ``local`` nor ``ray``."""
    if executor not in EXECUTORS:
        raise ConfigError(f"{key} must be one of {list(EXECUTORS)}, got {executor!r}")


def ray_module():
    """``ray``, or one clear error that says how to install it."""
    try:
        import ray
    except ImportError:
        raise ConfigError("the ray executor needs Ray: pip install 'safepred[ray]' (or "
                          "pip install ray), on this machine and every node") from None
    return ray


#: the settings of this process that every task gets (where runs are tracked, and no
#: window for the simulators)
TRAVELS = ("MLFLOW_TRACKING_URI", "SDL_VIDEODRIVER")


def connect(address: str | None = None):
    """Ray, initialised on ``address`` (module doc) once per process."""
    ray = ray_module()
    if not ray.is_initialized():
        try:
            ray.init(address=address, log_to_driver=False, include_dashboard=False)
        except ConnectionError as exc:
            raise ConfigError(f"cannot reach the Ray cluster at {address!r}: {exc}. Start one "
                              "(ray start --head), or leave the address out to run Ray on "
                              "this machine alone") from None
    return ray


def tasks(fn: Callable, args: Iterable[tuple], address: str | None = None,
          cpus: float = 1.0, gpus: float = 0.0, retries: int = 1, shared: tuple = (),
          by_value: bool = False) -> Iterator[tuple[int, Any, BaseException | None]]:
    """Run ``fn(*shared, *a)`` for each ``a`` of ``args`` as Ray tasks of ``cpus`` and
    ``gpus`` each, yielding ``(index, result, None)`` as each finishes, or ``(index, None,
    error)`` for a task that raised or whose worker died ``retries + 1`` times (Ray
    retries a task whose worker died, not one that raised: a raised error is the task's
    own outcome). ``shared`` goes into Ray's object store once, not once per task.
    ``by_value``: ``fn``'s module travels with it (a script the workers cannot import,
    such as a benchmark), not by name."""
    ray = connect(address)
    if by_value and fn.__module__ != "__main__":
        from ray import cloudpickle

        cloudpickle.register_pickle_by_value(sys.modules[fn.__module__])
    env = {k: os.environ[k] for k in TRAVELS if k in os.environ}
    remote = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=retries)(fn).options(
        runtime_env={"env_vars": env} if env else None)
    common = [ray.put(x) for x in shared]
    refs = {remote.remote(*common, *a): i for i, a in enumerate(args)}
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        ref = done[0]
        try:
            result, error = ray.get(ref), None
        except (ray.exceptions.RayTaskError, ray.exceptions.WorkerCrashedError,
                ray.exceptions.NodeDiedError, ray.exceptions.TaskCancelledError,
                ray.exceptions.RaySystemError) as exc:
            result, error = None, exc
        yield refs[ref], result, error  # outside the try: the consumer's errors are its own
