"""One error type for bad input, so entry points can print a single clear message."""


class SafepredError(Exception):
    """Bad input or state: the message names the problem and how to fix it."""


class ConfigError(SafepredError, ValueError):
    """A configuration value or key is wrong."""


class DataError(SafepredError, ValueError):
    """Data on disk is missing, corrupt or inconsistent."""
