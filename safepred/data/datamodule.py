"""``SequenceDataModule``: windows from the episode store, split by episode.

Splits are train / cal / val / test by whole episodes (seeded), so no episode feeds two
splits. Train is resampled 1:1 safe:unsafe with replacement (on the longest horizon's
label, the paper's balancing); the evaluation splits are left as they are. Frames stay
memory-mapped uint8 and are normalised to [0, 1] on the fly in ``__getitem__``.
"""

from __future__ import annotations

from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from safepred.data.store import EpisodeStore
from safepred.data.windows import LabelMode, Windows, build_windows
from safepred.errors import DataError

SPLITS = ("train", "cal", "val", "test")


def split_episodes(n: int, fractions: tuple[float, float, float, float], seed: int
                   ) -> dict[str, np.ndarray]:
    """Assign episode indices 0..n-1 to the four splits (each gets at least one)."""
    if len(fractions) != 4 or min(fractions) <= 0:
        raise DataError(f"split fractions must be 4 positive numbers, got {fractions}")
    if n < 4:
        raise DataError(f"splitting by episode needs at least 4 episodes, the store has {n}")
    order = np.random.default_rng(seed).permutation(n)
    f = np.asarray(fractions, float) / sum(fractions)
    counts = np.maximum(1, np.floor(f * n).astype(int))
    counts[0] = n - counts[1:].sum()
    bounds = np.concatenate([[0], np.cumsum(counts)])
    return {s: np.sort(order[bounds[i]:bounds[i + 1]]) for i, s in enumerate(SPLITS)}


class WindowDataset(Dataset):
    """Items: images (m, 3, H, W) float in [0, 1], actions (m, A), labels (K,) float."""

    def __init__(self, root: str | Path, names: list[str], windows: Windows,
                 indices: np.ndarray | None = None) -> None:
        self.root, self.names, self.windows = str(root), names, windows
        self.indices = np.arange(len(windows)) if indices is None else indices
        self._episodes = None  # opened lazily, once per worker process

    def __len__(self) -> int:
        return len(self.indices)

    def _load(self):
        if self._episodes is None:
            store = EpisodeStore.open(self.root)
            self._episodes = [store.load(n) for n in self.names]
        return self._episodes

    def __getitem__(self, j: int):
        i = int(self.indices[j])
        ep = self._load()[int(self.windows.episode[i])]
        end = int(self.windows.end[i])
        sl = slice(end - self.windows.window + 1, end + 1)
        images = torch.from_numpy(np.ascontiguousarray(ep.images[sl])).permute(0, 3, 1, 2)
        return {
            "images": images.float().div_(255.0),
            "actions": torch.from_numpy(np.ascontiguousarray(ep.actions[sl])),
            "labels": torch.from_numpy(self.windows.labels[i].astype(np.float32)),
        }

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_episodes"] = None  # memmaps are reopened in each worker
        return state


class SequenceDataModule(L.LightningDataModule):
    """Windows of ``window`` frames labelled at ``horizons`` from an episode store.

    Args:
        root: the episode store folder.
        window: m, frames per window.
        horizons: k values; a label per horizon.
        label: ``at`` (phi(x_{i+k})) or ``through`` (safe at every step i..i+k).
        splits: fractions of episodes for train, cal, val, test.
        balance: resample train 1:1 safe:unsafe with replacement.
    """

    def __init__(self, root: str, window: int = 4, horizons: list[int] = (30, 60, 90),
                 label: LabelMode = "at", splits: tuple[float, float, float, float] = (
                     0.55, 0.15, 0.15, 0.15), balance: bool = True, batch_size: int = 64,
                 num_workers: int = 0, seed: int = 0) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.root, self.window, self.horizons = root, window, list(horizons)
        self.label, self.splits, self.balance = label, tuple(splits), balance
        self.batch_size, self.num_workers, self.seed = batch_size, num_workers, seed
        self.datasets: dict[str, WindowDataset] = {}

    def setup(self, stage: str | None = None) -> None:
        if self.datasets:
            return
        store = EpisodeStore.open(self.root)
        names = store.names()
        safe = [np.asarray(store.load(n).safe) for n in names]
        windows = build_windows(safe, self.window, self.horizons, self.label)
        self.episode_splits = split_episodes(len(names), self.splits, self.seed)
        for split, eps in self.episode_splits.items():
            idx = np.flatnonzero(np.isin(windows.episode, eps))
            if len(idx) == 0:
                raise DataError(f"the {split} split has no windows; collect more episodes")
            if split == "train" and self.balance:
                idx = self._balanced(idx, windows.labels[idx, -1])
            self.datasets[split] = WindowDataset(self.root, names, windows, idx)

    def _balanced(self, idx: np.ndarray, y: np.ndarray) -> np.ndarray:
        safe, unsafe = idx[y == 1], idx[y == 0]
        if len(safe) == 0 or len(unsafe) == 0:
            missing = "unsafe" if len(unsafe) == 0 else "safe"
            raise DataError(
                f"the train split has no {missing} samples at horizon {self.horizons[-1]}; "
                "add perturbed controllers (collect.controllers noise/epsilon) or more episodes"
            )
        rng = np.random.default_rng(self.seed)
        n = max(len(safe), len(unsafe))
        out = np.concatenate([rng.choice(safe, n), rng.choice(unsafe, n)])
        return rng.permutation(out)

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        return DataLoader(self.datasets[split], batch_size=self.batch_size, shuffle=shuffle,
                          num_workers=self.num_workers,
                          persistent_workers=self.num_workers > 0)

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", False)

    def cal_dataloader(self) -> DataLoader:
        """The calibration split (for fitting calibrators, never for reporting)."""
        return self._loader("cal", False)
