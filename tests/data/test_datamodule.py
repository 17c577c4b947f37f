from pathlib import Path

import numpy as np
import pytest

from safepred.data.datamodule import SequenceDataModule
from safepred.data.splits import SPLITS, assign_splits, make_units
from safepred.data.store import Episode, EpisodeStore
from safepred.errors import DataError


def _store(path, lengths, ends=None, roles=None, seed=0, p_unsafe=0.2):
    store = EpisodeStore.create(path, {"image_shape": [8, 8, 3]})
    rng = np.random.default_rng(seed)
    for e, n in enumerate(lengths):
        safe = (rng.random(n) > p_unsafe).astype(np.uint8)
        imgs = np.full((n, 8, 8, 3), e % 256, np.uint8)  # pixel value = episode id
        meta = {"end": (ends or ["time_limit"] * len(lengths))[e]}
        if roles:
            meta["role"] = roles[e]
        store.write_episode(e, Episode(imgs, np.zeros((n, 2), np.float32),
                                       np.zeros((n, 1), np.float32), safe, meta))
    return store


def test_splits_are_disjoint_by_episode_and_stop_comes_from_train():
    units = make_units([30] * 40, gap=10)
    s = assign_splits(units, (0.4, 0.2, 0.2, 0.2), stop_fraction=0.25, seed=3)
    counts = np.bincount(s, minlength=5)
    assert counts.tolist() == [12, 4, 8, 8, 8]  # 16 train units, a quarter of them stop


def test_evaluation_episodes_fill_only_cal_val_test():
    roles = ["train"] * 10 + ["eval"] * 30
    units = make_units([30] * 40, gap=10, roles=roles)
    s = assign_splits(units, (0.4, 0.2, 0.2, 0.2), stop_fraction=0.2, seed=0)
    assert set(s[:10]) == {0, 1} and set(s[10:]) == {2, 3, 4}
    assert np.bincount(s[10:], minlength=5)[2:].tolist() == [10, 10, 10]


def test_too_little_data_is_a_clear_error_saying_how_much_would_do(tmp_path):
    with pytest.raises(DataError, match=r"at least 1880 steps"):
        make_units([300], gap=94)


def test_class_weights_balance_every_horizon_and_masks_weigh_nothing(tmp_path):
    _store(tmp_path, [30] * 24, ends=["failure", "time_limit"] * 12)
    dm = SequenceDataModule(str(tmp_path), window=4, horizons=[1, 3], batch_size=8)
    dm.setup()
    train = dm.datasets["train"]
    items = [train[j] for j in range(len(train))]
    w = np.stack([it["weight"].numpy() for it in items])
    y = np.stack([it["labels"].numpy() for it in items])
    m = np.stack([it["mask"].numpy() for it in items])
    assert (w[m == 0] == 0).all()
    for j in range(2):
        safe, unsafe = w[(y[:, j] == 1) & (m[:, j] == 1), j], w[(y[:, j] == 0) & (m[:, j] == 1), j]
        assert safe.sum() == pytest.approx(unsafe.sum(), rel=1e-5)  # 1:1 per horizon
    assert "weight" not in dm.datasets["val"][0]  # weights only where losses are computed


def test_splits_and_workers(tmp_path):
    _store(tmp_path, [30] * 30)
    dm = SequenceDataModule(str(tmp_path), window=4, horizons=[1, 3], batch_size=8,
                            num_workers=2)
    dm.setup()
    assert set(dm.datasets) == set(SPLITS)
    for split in SPLITS:
        ds = dm.datasets[split]
        assert set(ds.windows.episode[ds.indices]) <= set(dm.episode_splits[split])
    seen = {}
    for split, loader in [("train", dm.train_dataloader()), ("test", dm.test_dataloader()),
                          ("stop", dm.val_dataloader())]:
        batch = next(iter(loader))
        assert batch["images"].shape == (8, 4, 3, 8, 8) and batch["labels"].shape == (8, 2)
        assert batch["images"].max() <= 1.0
        seen[split] = set((batch["images"][:, 0, 0, 0, 0] * 255).round().int().tolist())
    assert not seen["train"] & seen["test"]  # no episode in two splits
    assert not seen["stop"] & (seen["train"] | seen["test"])  # Lightning's val loop = stop


def test_one_long_recording_is_split_in_gapped_blocks(tmp_path):
    n, window, horizons = 2500, 4, [30, 60, 90]
    _store(tmp_path, [n], ends=["end_of_recording"])
    dm = SequenceDataModule(str(tmp_path), window=window, horizons=horizons, batch_size=8)
    dm.setup()
    assert len(dm.units) >= 5 and all(dm.units_in(s) >= 1 for s in SPLITS)
    owner = np.full(n, -1)  # which split read each step (frames and label steps)
    reach = {}
    for i, split in enumerate(SPLITS):
        ds = dm.datasets[split]
        lo = ds.windows.end[ds.indices] - window + 1
        hi = np.minimum(ds.windows.end[ds.indices] + max(horizons), n - 1)
        spans = [np.arange(a, b + 1) for a, b in zip(lo, hi, strict=True)]
        steps = np.unique(np.concatenate(spans))
        assert (owner[steps] == -1).all(), f"{split} shares a step with another split"
        owner[steps] = i
        reach[split] = steps
    # footprints of different splits are at least window + max horizon apart
    s = owner[owner >= 0]
    pos = np.flatnonzero(owner >= 0)
    change = np.flatnonzero(s[1:] != s[:-1])
    assert (pos[change + 1] - pos[change] > window + max(horizons)).all()


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="counts /proc/self/fd")
def test_datasets_hold_no_file_open_however_many_episodes_and_fits(tmp_path):
    """A sweep runs fit after fit in one process: no dataset may keep a file open per
    episode (they piled up to 'Too many open files' in a 27-fit sweep)."""
    import os

    _store(tmp_path, [30] * 60)
    before = len(os.listdir("/proc/self/fd"))
    modules = []
    for _ in range(3):  # datasets of earlier "fits" still alive
        dm = SequenceDataModule(str(tmp_path), window=4, horizons=[1, 3], batch_size=8)
        dm.setup()
        for split in SPLITS:
            ds = dm.datasets[split]
            for j in range(0, len(ds), 7):  # reads frames of every episode of the split
                assert ds[j]["images"].shape == (4, 3, 8, 8)
        modules.append(dm)
    assert len(os.listdir("/proc/self/fd")) - before <= 2
    ep = modules[0].datasets["test"]
    e = int(ep.windows.episode[ep.indices[0]])
    assert (ep[0]["images"] * 255).round().int().unique().tolist() == [e]  # the right frames


def test_resampling_balances_the_drawn_train_windows_and_weighs_no_loss(tmp_path):
    """``balance: resample`` draws train windows so that safe and unsafe labels come out
    about even at every horizon with unweighted losses, where ``weights`` keeps the
    draw uniform and weighs the loss; the draw is seeded; stop stays class-weighted."""
    import torch

    _store(tmp_path, [40] * 60, p_unsafe=0.15)

    def drawn(balance, seed=0):
        dm = SequenceDataModule(str(tmp_path), window=2, horizons=[1, 2], batch_size=64,
                                balance=balance, seed=seed)
        dm.setup()
        labels, masks, weighted = [], [], []
        torch.manual_seed(0)
        for batch in dm.train_dataloader():
            labels.append(batch["labels"])
            masks.append(batch["mask"])
            weighted.append("weight" in batch)
        y, k = torch.cat(labels), torch.cat(masks) > 0
        return [float(y[k[:, j], j].mean()) for j in range(2)], weighted, dm

    safe_uniform, weighted, dm = drawn("weights")
    assert min(safe_uniform) > 0.8 and all(weighted)
    safe_resampled, weighted, dm = drawn("resample")
    # every horizon near even (a binomial draw of ~1,400 windows: sd about 0.013)
    assert max(abs(s - 0.5) for s in safe_resampled) < 0.05 and not any(weighted)
    assert "weight" in dm.datasets["stop"][0]
    assert drawn("resample")[0] == safe_resampled  # seeded
    assert drawn(True)[0] == safe_uniform  # the old boolean still means loss weights
    with pytest.raises(Exception, match="weights, resample or none"):
        SequenceDataModule(str(tmp_path), balance="oversample")


def test_train_and_stop_items_carry_the_true_state_standardized_on_train(tmp_path):
    """State supervision's target: the window's last state, scaled by the train episodes'
    mean and sd; cal, val and test items (which no encoder trains on) carry none."""
    store = EpisodeStore.create(tmp_path, {"image_shape": [8, 8, 3]})
    rng = np.random.default_rng(0)
    for e in range(30):
        states = (rng.normal(size=(30, 2)) * [1.0, 10.0] + [0.0, 5.0]).astype(np.float32)
        store.write_episode(e, Episode(np.zeros((30, 8, 8, 3), np.uint8),
                                       np.zeros((30, 2), np.float32), states,
                                       (rng.random(30) > 0.3).astype(np.uint8),
                                       {"end": "time_limit"}))
    dm = SequenceDataModule(str(tmp_path), window=4, horizons=[1, 3], batch_size=8)
    dm.setup()
    mean, sd = dm.state_scale
    train = np.concatenate([store.load(dm.names[e]).states for e in dm.episode_splits["train"]])
    assert np.allclose(mean, train.mean(0)) and np.allclose(sd, train.std(0))
    ds = dm.datasets["train"]
    item = ds[0]
    e, end = int(ds.windows.episode[ds.indices[0]]), int(ds.windows.end[ds.indices[0]])
    want = (store.load(dm.names[e]).states[end] - mean) / sd
    assert np.allclose(item["state"].numpy(), want, atol=1e-5)
    assert "state" in dm.datasets["stop"][0]
    assert all("state" not in dm.datasets[s][0] for s in ("cal", "val", "test"))
    _store(tmp_path / "flat", [30] * 30)  # states all 0, as a real car's tubs record them
    flat = SequenceDataModule(str(tmp_path / "flat"), window=4, horizons=[1])
    flat.setup()
    assert flat.state_scale is None and "state" not in flat.datasets["train"][0]
