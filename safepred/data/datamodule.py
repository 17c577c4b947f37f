"""``SequenceDataModule``: windows from the episode store, split by episode.

Splits are train / cal / val / test by whole episodes (seeded), so no episode feeds two
splits. Train is resampled 1:1 safe:unsafe with replacement (on the longest horizon's
label, the paper's balancing); the evaluation splits are left as they are. Frames stay
memory-mapped uint8 and are normalised to [0, 1] on the fly in ``__getitem__``.
"""

from __future__ import annotations

import os
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from safepred.data.store import EpisodeStore
from safepred.data.windows import LabelMode, Windows, build_windows
from safepred.errors import DataError

SPLITS = ("train", "cal", "val", "test")


def uint8_to_chw(frames: np.ndarray) -> torch.Tensor:
    """uint8 frames (..., H, W, 3) -> float (..., 3, H, W) in [0, 1], as the models take them."""
    # a copy: memory-mapped frames are read-only, which torch.from_numpy warns about
    return torch.from_numpy(np.array(frames, np.uint8)).movedim(-1, -3).float().div_(255.0)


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
    """Items: images (m, 3, H, W) float in [0, 1], actions (m, A), labels (K,) float.

    In latent mode (``latent_dir`` set, see ``data.latents``) items carry the cached
    latents (m, D) instead of images, and ``future`` (K, n, D): the true latents of the n
    frames ending at each horizon, the forecaster's targets (``future_codes`` likewise for
    discrete codes).
    """

    def __init__(self, root: str | Path, names: list[str], windows: Windows,
                 indices: np.ndarray | None = None) -> None:
        self.root, self.names, self.windows = str(root), names, windows
        self.indices = np.arange(len(windows)) if indices is None else indices
        self._episodes = None  # opened lazily, once per worker process
        self.latent_dir: str | None = None
        self.out_steps = 1
        self._latents = None
        self._fds: dict[int, int] | None = None

    def __len__(self) -> int:
        return len(self.indices)

    def _load(self):
        if self._episodes is None:
            store = EpisodeStore.open(self.root)
            self._episodes = [store.load(n) for n in self.names]
        return self._episodes

    def _frames(self, e: int, images: np.ndarray, start: int, stop: int) -> np.ndarray:
        """Frames start..stop-1 by a positional read of the memory-mappable file: exactly
        the bytes needed, and no file pages left mapped into this process (which would
        count towards its RSS as the epoch walks the dataset)."""
        if not isinstance(images, np.memmap):
            return np.ascontiguousarray(images[start:stop])
        if self._fds is None:
            self._fds = {}
        fd = self._fds.get(e)
        if fd is None:
            fd = self._fds[e] = os.open(images.filename, os.O_RDONLY)
        frame = int(np.prod(images.shape[1:]))
        buf = os.pread(fd, (stop - start) * frame, images.offset + start * frame)
        return np.frombuffer(bytearray(buf), np.uint8).reshape(stop - start, *images.shape[1:])

    def _load_latents(self):
        if self._latents is None:
            from safepred.data.latents import load_latents

            self._latents = [load_latents(self.latent_dir, n) for n in self.names]
        return self._latents

    def __getitem__(self, j: int):
        i = int(self.indices[j])
        e = int(self.windows.episode[i])
        ep = self._load()[e]
        end = int(self.windows.end[i])
        sl = slice(end - self.windows.window + 1, end + 1)
        item = {
            "actions": torch.from_numpy(np.array(ep.actions[sl], np.float32)),
            "labels": torch.from_numpy(self.windows.labels[i].astype(np.float32)),
        }
        if self.latent_dir is None:
            frames = self._frames(e, ep.images, sl.start, sl.stop)
            item["images"] = uint8_to_chw(frames)
            return item
        lat, codes = self._load_latents()[e]
        item["latents"] = torch.from_numpy(np.ascontiguousarray(lat[sl]))
        n = self.out_steps
        future = [np.arange(end + k - n + 1, end + k + 1) for k in self.windows.horizons]
        item["future"] = torch.from_numpy(np.stack([lat[f] for f in future]))
        if codes is not None:
            item["future_codes"] = torch.from_numpy(np.stack([codes[f] for f in future]))
        return item

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_episodes"] = None  # memmaps are reopened in each worker
        state["_latents"] = None
        state["_fds"] = None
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

    def __init__(self, root: str | None = None, window: int = 4, horizons: list[int] = (30, 60, 90),
                 label: LabelMode = "at", splits: tuple[float, float, float, float] = (
                     0.55, 0.15, 0.15, 0.15), balance: bool = True, batch_size: int = 64,
                 num_workers: int = 0, seed: int = 0) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.root, self.window, self.horizons = root, window, list(horizons)
        self.label, self.splits, self.balance = label, tuple(splits), balance
        self.batch_size, self.num_workers, self.seed = batch_size, num_workers, seed
        self.datasets: dict[str, WindowDataset] = {}

    @property
    def store(self) -> EpisodeStore:
        if self.root is None:
            raise DataError("data.root is not set: give a `collect:` section or data.root")
        return EpisodeStore.open(self.root)

    @property
    def action_dim(self) -> int:
        return int(self.store.manifest.get("action_dim", 2))

    @property
    def image_size(self) -> int:
        return int(self.store.manifest["image_shape"][0])

    def setup(self, stage: str | None = None) -> None:
        if self.datasets:
            return
        if min(self.horizons) < 1:
            raise DataError(f"horizons must be >= 1, got {self.horizons}")
        store = self.store
        self.names = store.names()
        self.safe = [np.asarray(store.load(n).safe) for n in self.names]
        windows = build_windows(self.safe, self.window, self.horizons, self.label)
        self.episode_splits = split_episodes(len(self.names), self.splits, self.seed)
        self.datasets = self._split(windows, balance_on=-1)

    def _split(self, windows: Windows, balance_on: int) -> dict[str, WindowDataset]:
        out = {}
        for split, eps in self.episode_splits.items():
            idx = np.flatnonzero(np.isin(windows.episode, eps))
            if len(idx) == 0:
                raise DataError(f"the {split} split has no windows; collect more episodes")
            if split == "train" and self.balance:
                idx = self._balanced(idx, windows.labels[idx, balance_on])
            out[split] = WindowDataset(self.root, self.names, windows, idx)
        return out

    def use_latents(self, latent_dir: str | Path | None, out_steps: int = 1) -> None:
        """Serve cached latents (``None``: images again) to every split."""
        for ds in self.datasets.values():
            ds.latent_dir = None if latent_dir is None else str(latent_dir)
            ds.out_steps, ds._latents = out_steps, None

    def evaluator_datasets(self, length: int, latent_dir: str | Path | None = None
                           ) -> dict[str, WindowDataset]:
        """Windows of ``length`` frames labelled with the safety of their last frame
        (horizon 0): the data an evaluator V is trained on (real frames or true latents)."""
        self.setup()
        windows = build_windows(self.safe, length, [0], self.label)
        out = self._split(windows, balance_on=0)
        for ds in out.values():
            ds.latent_dir = None if latent_dir is None else str(latent_dir)
        return out

    def loader(self, dataset: WindowDataset, shuffle: bool) -> DataLoader:
        return DataLoader(dataset, batch_size=self.batch_size, shuffle=shuffle,
                          num_workers=self.num_workers, persistent_workers=self.num_workers > 0)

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
        return self.loader(self.datasets[split], shuffle)

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", False)

    def cal_dataloader(self) -> DataLoader:
        """The calibration split (for fitting calibrators, never for reporting)."""
        return self._loader("cal", False)
