"""One error type for bad input, so entry points can print a single clear message."""


class SafepredError(Exception):
    """Bad input or state: the message names the problem and how to fix it."""


class ConfigError(SafepredError, ValueError):
    """A configuration value or key is wrong."""


class DataError(SafepredError, ValueError):
    """Data on disk is missing, corrupt or inconsistent."""


def run_main(fn, *args) -> int:
    """Run an entry point; bad input ends it with one clear message and exit code 2."""
    import sys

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
