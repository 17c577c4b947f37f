"""Atomic writes: write under a temporary sibling name, then rename into place.

Every temporary has one name, ``.tmp-<target name>-<pid>``, next to its target, so a
crash never leaves a half-written target, and the next writer of the same target removes
the temporaries of writers that died (``remove_stale``) while a live writer's are kept.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

PREFIX = ".tmp-"


def tmp_name(path: Path) -> Path:
    """The temporary sibling this process writes ``path`` under.

    Args:
        path: the final file or folder.

    Returns:
        ``<parent>/.tmp-<name>-<pid>``.
    """
    return path.with_name(f"{PREFIX}{path.name}-{os.getpid()}")


def writer_alive(tmp_name: str) -> bool:
    """Whether the process that is writing ``.tmp-<name>-<pid>`` still runs.

    Args:
        tmp_name: the temporary's file name; its pid is the part after the last ``-``.

    Returns:
        False for a name without a pid, a dead pid or this process's own pid (a
        leftover of an earlier write of this process); True for a live other process.
    """
    try:
        pid = int(tmp_name.rsplit("-", 1)[1])
    except (IndexError, ValueError):
        return False
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale(folder: Path, prefix: str) -> None:
    """Remove the ``<prefix>*-<pid>`` temp files or folders in ``folder`` whose writer died.

    Args:
        folder: where the temporaries lie.
        prefix: the start of their names, e.g. ``.tmp-<target name>-``.
    """
    for leftover in Path(folder).glob(f"{prefix}*"):
        if not writer_alive(leftover.name):
            _remove(leftover)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


@contextmanager
def atomic_path(path: str | Path, *, replace_folder: bool = False) -> Iterator[Path]:
    """Write ``path`` through a temporary sibling that is renamed into place on success.

    The parent folder is created and stale temporaries of dead writers of ``path`` are
    removed first. The yielded temporary does not exist: the caller creates a file or a
    folder there. On normal exit it is renamed to ``path`` (``os.replace``); on an
    exception it is removed and the exception re-raised, so ``path`` is never half written.

    Args:
        path: the final file or folder.
        replace_folder: remove an existing folder at ``path`` just before the rename (an
            incomplete leftover); without it, renaming over a non-empty folder fails.

    Yields:
        The temporary path, ``.tmp-<name>-<pid>`` next to ``path``.

    Example:
        >>> with atomic_path("out/result.json") as tmp:  # doctest: +SKIP
        ...     tmp.write_text("{}")
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(path.parent, f"{PREFIX}{path.name}-")
    tmp = tmp_name(path)
    try:
        yield tmp
        if replace_folder and path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        _remove(tmp)
        raise


def write_json_atomic(path: str | Path, data: Any) -> None:
    """Write ``data`` as indented, key-sorted JSON to ``path`` atomically.

    Args:
        path: the JSON file.
        data: anything ``json.dumps`` takes; other values are written as ``str``.
    """
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=str))
