import numpy as np
import pytest

from safepred.data.store import Episode, EpisodeStore
from safepred.errors import DataError


def _episode(n=5, size=8):
    return Episode(np.zeros((n, size, size, 3), np.uint8), np.zeros((n, 2), np.float32),
                   np.zeros((n, 3), np.float32), np.ones(n, np.uint8), {"seed": 1})


def test_write_and_memory_mapped_load(tmp_path):
    store = EpisodeStore.create(tmp_path, {"image_shape": [8, 8, 3], "config": {"a": 1}})
    store.write_episode(0, _episode())
    ep = EpisodeStore.open(tmp_path).load(0)
    assert isinstance(ep.images, np.memmap) and len(ep) == 5 and ep.meta["seed"] == 1
    with pytest.raises(DataError, match="already exists"):
        store.write_episode(0, _episode())


def test_interrupted_write_leaves_nothing_that_reads_as_valid(tmp_path):
    store = EpisodeStore.create(tmp_path, {"image_shape": [8, 8, 3]})
    half = store.episodes_dir / ".tmp-ep_000001-123"
    half.mkdir()
    (half / "images.npy").write_bytes(b"partial")
    reopened = EpisodeStore.open(tmp_path)
    assert reopened.names() == [] and not half.exists()


def test_validation_names_the_bad_file(tmp_path):
    store = EpisodeStore.create(tmp_path, {"image_shape": [8, 8, 3]})
    store.write_episode(0, _episode())
    bad = store.episodes_dir / "ep_000000" / "actions.npy"
    np.save(bad, np.zeros((4, 2), np.float32))
    with pytest.raises(DataError, match="actions has 4 rows"):
        store.load(0)
    with pytest.raises(DataError, match=r"images have shape \[9, 9, 3\]"):
        store.write_episode(1, _episode(size=9))
    (store.episodes_dir / "ep_000000" / "safe.npy").unlink()
    with pytest.raises(DataError, match="safe.npy is missing"):
        store.load(0)


def test_changed_config_is_refused_same_config_resumes(tmp_path):
    EpisodeStore.create(tmp_path, {"config": {"seed": 0}}).write_episode(0, _episode())
    assert EpisodeStore.create(tmp_path, {"config": {"seed": 0}}).has(0)
    with pytest.raises(DataError, match=r"different config \(differs in \['seed'\]\)"):
        EpisodeStore.create(tmp_path, {"config": {"seed": 1}})


def test_open_missing_store_says_how_to_make_one(tmp_path):
    with pytest.raises(DataError, match="safepred.collect"):
        EpisodeStore.open(tmp_path / "none")


def test_open_keeps_the_temporary_folder_of_a_live_writer(tmp_path):
    import subprocess
    import sys

    store = EpisodeStore.create(tmp_path, {"image_shape": [8, 8, 3]})
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        live = store.episodes_dir / f".tmp-ep_000003-{proc.pid}"
        live.mkdir()
        EpisodeStore.open(tmp_path)
        assert live.exists()  # another process is still writing it
    finally:
        proc.kill()
        proc.wait()
    EpisodeStore.open(tmp_path)
    assert not live.exists()


def _labelled(n=6, safe=None, actions=None):
    return Episode(np.zeros((n, 8, 8, 3), np.uint8),
                   np.zeros((n, 2), np.float32) if actions is None else actions,
                   np.zeros((n, 1), np.float32),
                   np.ones(n, np.uint8) if safe is None else safe, {"end": "time_limit"})


def test_damage_names_itself(tmp_path):
    """A sealed store names a deleted episode, a file whose size changed or a flipped
    bit; labels other than 0/1 and NaN actions are refused with their episode and step."""
    import shutil

    store = EpisodeStore.create(tmp_path / "s", {"image_shape": [8, 8, 3]})
    for i in range(3):
        store.write_episode(i, _labelled())
    store.verify()  # no seal yet: nothing to check against
    store.seal()
    store.verify()
    shutil.rmtree(store.episodes_dir / "ep_000001")
    with pytest.raises(DataError, match=r"lacks 1 of the 3 episodes .*ep_000001"):
        store.verify()
    store.write_episode(1, _labelled())
    store.verify()
    flipped = store.episodes_dir / "ep_000001" / "images.npy"
    original = flipped.read_bytes()
    data = bytearray(original)
    data[-5] ^= 0x01  # one bit of one pixel, the size unchanged
    flipped.write_bytes(bytes(data))
    store.verify(content=False)  # sizes alone cannot see it
    with pytest.raises(DataError, match=r"ep_000001/images.npy has changed since it was "
                                        r"written .*same size"):
        store.verify()
    flipped.write_bytes(original)
    images = store.episodes_dir / "ep_000002" / "images.npy"
    images.write_bytes(images.read_bytes()[:-10])
    with pytest.raises(DataError, match=r"ep_000002/images.npy has \d+ bytes.*damaged"):
        store.verify()
    with pytest.raises(DataError, match="safe holds 7 at step 2"):
        store.write_episode(5, _labelled(safe=np.array([1, 1, 7, 1, 1, 1], np.uint8)))
    bad = np.zeros((6, 2), np.float32)
    bad[4, 1] = np.nan
    with pytest.raises(DataError, match="NaN or inf at step 4"):
        store.write_episode(6, _labelled(actions=bad))
    np.save(store.episodes_dir / "ep_000000" / "safe.npy", np.full(6, 7, np.uint8))
    with pytest.raises(DataError, match="ep_000000: safe holds 7"):
        store.load(0)
