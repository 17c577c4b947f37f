import json
import os
import subprocess
import sys

import pytest

from safepred.atomic import atomic_path, remove_stale, tmp_name, write_json_atomic, writer_alive


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_tmp_name_is_one_hidden_sibling_per_process(tmp_path):
    assert tmp_name(tmp_path / "a.csv") == tmp_path / f".tmp-a.csv-{os.getpid()}"


def test_a_crash_leaves_neither_target_nor_temp(tmp_path):
    target = tmp_path / "sub" / "out.json"
    with pytest.raises(RuntimeError, match="crash"):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("crash")
    assert not target.exists() and list(target.parent.iterdir()) == []
    folder = tmp_path / "folder"
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(folder) as tmp:
            (tmp / "deep").mkdir(parents=True)
            raise KeyboardInterrupt
    assert not folder.exists() and not tmp.exists()


def test_a_crash_keeps_the_old_target(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(ValueError):
        with atomic_path(target) as tmp:
            tmp.write_text("new, half")
            raise ValueError
    assert target.read_text() == "old" and sorted(tmp_path.iterdir()) == [target]


def test_a_completed_write_replaces(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with atomic_path(target) as tmp:
        assert not tmp.exists()
        tmp.write_text("new")
    assert target.read_text() == "new" and sorted(tmp_path.iterdir()) == [target]
    write_json_atomic(tmp_path / "d.json", {"b": 1, "a": [2]})
    assert json.loads((tmp_path / "d.json").read_text()) == {"a": [2], "b": 1}


def test_a_folder_replaces_a_leftover_only_when_asked(tmp_path):
    target = tmp_path / "cache"
    (target / "part").mkdir(parents=True)
    with pytest.raises(OSError):
        with atomic_path(target) as tmp:
            (tmp / "DONE").mkdir(parents=True)
    assert (target / "part").exists() and not tmp.exists()
    with atomic_path(target, replace_folder=True) as tmp:
        (tmp / "DONE").mkdir(parents=True)
    assert sorted(p.name for p in target.iterdir()) == ["DONE"]


def test_stale_temp_of_a_dead_writer_is_removed_a_live_one_kept(tmp_path):
    target = tmp_path / "out.csv"
    dead_file = tmp_path / f".tmp-out.csv-{_dead_pid()}"
    dead_file.write_text("half")
    dead_dir = tmp_path / f".tmp-out.csv-{_dead_pid()}"
    (dead_dir / "x").mkdir(parents=True)
    other = tmp_path / f".tmp-other.csv-{_dead_pid()}"  # another target's: not ours to judge
    other.write_text("half")
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        live = tmp_path / f".tmp-out.csv-{proc.pid}"
        live.write_text("being written")
        assert writer_alive(live.name) and not writer_alive(dead_file.name)
        with atomic_path(target) as tmp:
            tmp.write_text("done")
        assert not dead_file.exists() and not dead_dir.exists()
        assert live.exists() and other.exists() and target.read_text() == "done"
    finally:
        proc.kill()
        proc.wait()
    remove_stale(tmp_path, ".tmp-")
    assert sorted(tmp_path.iterdir()) == [target]


def test_writer_alive_of_names_without_pid_and_of_this_process():
    assert not writer_alive(".tmp-out.csv")
    assert not writer_alive(f".tmp-out.csv-{os.getpid()}")  # a leftover of this process
