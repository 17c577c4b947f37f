"""One error type for bad input, so entry points can print a single clear message."""

import errno
import sys


class SafepredError(Exception):
    """Bad input or state: the message names the problem and how to fix it."""


class ConfigError(SafepredError, ValueError):
    """A configuration value or key is wrong."""


class DataError(SafepredError, ValueError):
    """Data on disk is missing, corrupt or inconsistent."""


def disk_full(exc: BaseException | None) -> str | None:
    """Where a full disk shows in ``exc`` or the exceptions behind it (an ``ENOSPC``
    OSError's file, or SQLite's "database or disk is full"), else None."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
            return str(exc.filename or exc)
        if "database or disk is full" in str(exc):
            return "the MLflow database"
        exc = exc.__cause__ or exc.__context__
    return None


def run_main(fn, *args) -> int:
    """Run an entry point; bad input ends it with one clear message and exit code 2."""
    try:
        fn(*args)
    except SystemExit as exc:  # --help / --print_config
        if exc.code in (0, None):
            return 0
        raise
    except SafepredError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0
