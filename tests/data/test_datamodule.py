import numpy as np
import pytest

from safepred.data.datamodule import SequenceDataModule, split_episodes
from safepred.errors import DataError


def test_splits_are_disjoint_by_episode():
    s = split_episodes(20, (0.55, 0.15, 0.15, 0.15), seed=3)
    all_eps = np.concatenate(list(s.values()))
    assert sorted(all_eps.tolist()) == list(range(20))
    assert all(len(v) >= 1 for v in s.values())


def test_too_few_episodes_to_split_is_a_clear_error(donkey_store):
    cfg, store = donkey_store
    dm = SequenceDataModule(str(store.root), window=3, horizons=[2, 5], splits=(1, 1, 1, 1),
                            batch_size=4, balance=False)
    with pytest.raises(DataError, match="at least 4 episodes"):
        dm.setup()


def test_balanced_train_and_workers(tmp_path):
    from safepred.data.store import Episode, EpisodeStore

    store = EpisodeStore.create(tmp_path, {"image_shape": [8, 8, 3]})
    rng = np.random.default_rng(0)
    for e in range(8):
        n = 30
        safe = (rng.random(n) > 0.2).astype(np.uint8)
        imgs = np.full((n, 8, 8, 3), e, np.uint8)  # pixel value = episode id
        store.write_episode(e, Episode(imgs, np.zeros((n, 2), np.float32),
                                       np.zeros((n, 1), np.float32), safe, {}))
    dm = SequenceDataModule(str(tmp_path), window=4, horizons=[1, 3], batch_size=8,
                            num_workers=2)
    dm.setup()
    train = dm.datasets["train"]
    y = train.windows.labels[train.indices, -1]
    assert y.mean() == 0.5  # 1:1 safe:unsafe on train
    for split in ("cal", "val", "test"):
        ds = dm.datasets[split]
        assert set(ds.windows.episode[ds.indices]) <= set(dm.episode_splits[split])
    seen = {}
    for split, loader in [("train", dm.train_dataloader()), ("test", dm.test_dataloader())]:
        batch = next(iter(loader))
        assert batch["images"].shape == (8, 4, 3, 8, 8) and batch["labels"].shape == (8, 2)
        assert batch["images"].max() <= 1.0
        seen[split] = set((batch["images"][:, 0, 0, 0, 0] * 255).round().int().tolist())
    assert not seen["train"] & seen["test"]  # no episode in two splits
