"""Quiet by default: the project's own messages and warnings stay visible, third-party
tips and known-harmless warnings are dropped. ``SAFEPRED_VERBOSE=1`` shows everything."""

from __future__ import annotations

import logging
import os
import re
import warnings

#: log lines of Lightning that advertise products or state the obvious on a CPU machine
_LOG_NOISE = ("💡 Tip", "GPU available", "TPU available", "HPU available")
#: third-party warnings that say nothing about the user's data or config
_WARNING_NOISE = (
    r".*Add type hints to the `predict` method.*",
    r".*Inferred schema contains integer column.*",
    r".*isinstance\(treespec, LeafSpec\)` is deprecated.*",
    r".*does not have many workers.*",
    r".*module\(s\) in eval mode.*",
    r".*is smaller than the logging interval.*",
    r".*LightningCLI's args parameter is intended.*",
)


class _DropNoise(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not any(n in message for n in _LOG_NOISE)


def quiet() -> None:
    """Install the filters (idempotent); nothing changes with ``SAFEPRED_VERBOSE=1``."""
    if os.environ.get("SAFEPRED_VERBOSE", "").strip() not in ("", "0"):
        return
    noise = _DropNoise()
    for name in ("lightning.pytorch", "lightning.fabric",
                 "lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero"):
        log = logging.getLogger(name)
        if not any(isinstance(f, _DropNoise) for f in log.filters):
            log.addFilter(noise)
        for handler in log.handlers:
            if not any(isinstance(f, _DropNoise) for f in handler.filters):
                handler.addFilter(noise)
    for name in ("alembic.runtime.migration", "mlflow.pyfunc"):
        # "Creating initial MLflow database tables...", "Validating input example ...": a
        # new store, a model being logged: nothing to act on
        logging.getLogger(name).setLevel(logging.WARNING)
    # its database errors are raised again as exceptions (which the entry points name
    # in one line); the log adds a traceback of each on the way
    logging.getLogger("mlflow.store.db.utils").setLevel(logging.CRITICAL)
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    for pattern in _WARNING_NOISE:
        warnings.filterwarnings("ignore", message=pattern)
    # MLflow shows its own warnings under a filter it sets itself ("once"), which
    # outranks the ones above: drop the noise where warnings are shown
    show = warnings.showwarning
    if not getattr(show, "_safepred_quiet", False):
        noise = [re.compile(p, re.I) for p in _WARNING_NOISE]

        def quiet_show(message, category, filename, lineno, file=None, line=None):
            if not any(n.match(str(message)) for n in noise):
                show(message, category, filename, lineno, file, line)

        quiet_show._safepred_quiet = True
        warnings.showwarning = quiet_show
