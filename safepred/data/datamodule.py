"""``SequenceDataModule``: windows from the episode store, split by independent units.

Five splits by whole episodes (or gapped blocks of long recordings, see ``data.splits``):
train, stop (early stopping), cal, val (conformal bounds only), test; no unit feeds two
splits. Labels whose horizon passes a failure end are unsafe, those past a censoring end
are masked for that horizon (see ``data.windows``). ``balance`` balances safe and unsafe
train labels per horizon: by loss weights (class weights from the train split), or by
resampling the train windows with weights raked to balance every horizon at once.
Frames stay memory-mapped uint8 and are normalised to [0, 1] on the fly in
``__getitem__``.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from types import SimpleNamespace
from typing import Literal, NamedTuple

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, WeightedRandomSampler

from safepred.data.latents import load_latents
from safepred.data.splits import SPLITS, assign_splits, make_units, step_splits, window_splits
from safepred.data.store import EpisodeStore
from safepred.data.windows import LabelMode, Windows, build_windows
from safepred.errors import ConfigError, DataError


def uint8_to_chw(frames: np.ndarray) -> torch.Tensor:
    """uint8 frames (..., H, W, 3) -> float (..., 3, H, W) in [0, 1], as the models take them."""
    # a copy: memory-mapped frames are read-only, which torch.from_numpy warns about
    return torch.from_numpy(np.array(frames, np.uint8)).movedim(-1, -3).float().div_(255.0)


def class_weights(labels: np.ndarray, known: np.ndarray) -> np.ndarray:
    """(K, 2) loss weights of unsafe / safe labels per horizon: each class gets half the
    weight of the known labels (a horizon with one class only keeps weight 1)."""
    out = np.ones((labels.shape[1], 2), np.float32)
    for j in range(labels.shape[1]):
        y = labels[known[:, j], j]
        n, n_safe = len(y), int(y.sum())
        if 0 < n_safe < n:
            out[j] = [n / (2 * (n - n_safe)), n / (2 * n_safe)]
    return out


def resample_weights(labels: np.ndarray, known: np.ndarray, iterations: int = 100
                     ) -> np.ndarray:
    """Drawing weight of each window such that, drawn by them, every horizon's known safe
    and unsafe labels weigh the same (as far as one weight per window allows: raking, i.e.
    iterative proportional fitting over the horizons); a window with no known label is
    never drawn, a horizon with one class only is left as it is."""
    y, known = labels > 0.5, known.astype(bool)
    w = known.any(1).astype(float)
    for _ in range(iterations):
        worst = 0.0
        for j in range(labels.shape[1]):
            safe, unsafe = known[:, j] & y[:, j], known[:, j] & ~y[:, j]
            s, u = w[safe].sum(), w[unsafe].sum()
            if s <= 0 or u <= 0:
                continue
            worst = max(worst, abs(s - u) / (s + u))
            w[safe] *= (s + u) / (2 * s)
            w[unsafe] *= (s + u) / (2 * u)
        if worst < 1e-4:
            break
    return w / w.mean() if w.any() else w


class FramesFile(NamedTuple):
    """Where an episode's frames lie: a ``.npy`` file, the data's byte offset, its shape."""

    path: str
    offset: int
    shape: tuple[int, ...]


class WindowDataset(Dataset):
    """Items: images (m, 3, H, W) float in [0, 1], actions (m, A), labels (K,) float.

    In latent mode (``latent_dir`` set, see ``data.latents``) items carry the cached
    latents (m, D) instead of images, and ``future`` (K, n, D): the true latents of the n
    frames ending at each horizon, the forecaster's targets (``future_codes`` likewise for
    discrete codes).

    With ``state_scale`` set (the mean and sd of the recorded true states of the train
    episodes), image items also carry ``state`` (S,): the standardized true state at the
    window's last step, the privileged target of an encoder's state supervision (training
    only; nothing at run time reads a state).
    """

    def __init__(self, root: str | Path, names: list[str], windows: Windows,
                 indices: np.ndarray | None = None) -> None:
        self.root, self.names, self.windows = str(root), names, windows
        self.indices = np.arange(len(windows)) if indices is None else indices
        #: the independent unit (episode or block) of each item, for grouped statistics
        self.groups = np.asarray(windows.episode[self.indices])
        #: (K, 2) loss weights of unsafe / safe labels, or None (no "weight" in items)
        self.weights: np.ndarray | None = None
        #: per-item drawing weights of a balanced resampling (``balance: resample``)
        self.sample_weights: np.ndarray | None = None
        self.split = ""
        self._episodes = None  # opened lazily, once per worker process
        self.latent_dir: str | None = None
        self.out_steps = 1
        self._latents = None
        self.state_scale: tuple[np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.indices)

    def _load(self):
        """Each episode's actions and where its frames lie (a memory-mapped frames file is
        replaced by its ``FramesFile``): the dataset holds no file open between reads, so
        any number of episodes and datasets stay within the limit of open files."""
        if self._episodes is None:
            store = EpisodeStore.open(self.root)
            self._episodes = []
            for n in self.names:
                ep = store.load(n)
                images = ep.images
                if isinstance(images, np.memmap):
                    images = FramesFile(str(images.filename), int(images.offset),
                                        tuple(images.shape))
                self._episodes.append(SimpleNamespace(actions=ep.actions, images=images,
                                                      states=np.asarray(ep.states)))
                del ep
        return self._episodes

    def _frames(self, e: int, images, start: int, stop: int) -> np.ndarray:
        """Frames start..stop-1 by a positional read of the frames file: exactly the bytes
        needed, no file pages left mapped into this process (which would count towards its
        RSS as the epoch walks the dataset) and no file left open."""
        if not isinstance(images, FramesFile):
            return np.ascontiguousarray(images[start:stop])
        frame = int(np.prod(images.shape[1:]))
        fd = os.open(images.path, os.O_RDONLY)
        try:
            buf = os.pread(fd, (stop - start) * frame, images.offset + start * frame)
        finally:
            os.close(fd)
        return np.frombuffer(bytearray(buf), np.uint8).reshape(stop - start, *images.shape[1:])

    def _load_latents(self):
        if self._latents is None:
            self._latents = [load_latents(self.latent_dir, n) for n in self.names]
        return self._latents

    def __getitem__(self, j: int):
        i = int(self.indices[j])
        e = int(self.windows.episode[i])
        ep = self._load()[e]
        end = int(self.windows.end[i])
        sl = slice(end - self.windows.window + 1, end + 1)
        known = self.windows.known[i]
        item = {
            "actions": torch.from_numpy(np.array(ep.actions[sl], np.float32)),
            "labels": torch.from_numpy(self.windows.labels[i].astype(np.float32)),
            "mask": torch.from_numpy(known.astype(np.float32)),
        }
        if self.weights is not None:
            y = self.windows.labels[i].astype(int)
            w = self.weights[np.arange(len(y)), y] * known
            item["weight"] = torch.from_numpy(w.astype(np.float32))
        if self.latent_dir is None:
            frames = self._frames(e, ep.images, sl.start, sl.stop)
            item["images"] = uint8_to_chw(frames)
            if self.state_scale is not None:
                mean, sd = self.state_scale
                item["state"] = torch.from_numpy(
                    ((ep.states[end] - mean) / sd).astype(np.float32))
            return item
        lat, codes = self._load_latents()[e]
        item["latents"] = torch.from_numpy(np.array(lat[sl]))  # a copy: the cache is read-only
        n, last = self.out_steps, len(lat) - 1
        # the forecaster's targets; those past the episode's end are clipped and masked
        future = [np.minimum(np.arange(end + k - n + 1, end + k + 1), last)
                  for k in self.windows.horizons]
        item["future"] = torch.from_numpy(np.stack([lat[f] for f in future]))
        item["future_mask"] = torch.tensor(
            [float(end + k <= last) for k in self.windows.horizons])
        if codes is not None:
            item["future_codes"] = torch.from_numpy(np.stack([codes[f] for f in future]))
        return item

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_episodes"] = None  # memmaps are reopened in each worker
        state["_latents"] = None
        return state


class SequenceDataModule(L.LightningDataModule):
    """Windows of ``window`` frames labelled at ``horizons`` from an episode store.

    Args:
        root: the episode store folder.
        window: m, frames per window.
        horizons: k values; a label per horizon.
        label: ``at`` (phi(x_{i+k})) or ``through`` (safe at every step i..i+k).
        splits: fractions of units for train, cal, val, test (with evaluation episodes in
            the store, cal / val / test share those and train takes the training ones).
        stop_fraction: share of the train units held out for early stopping (``stop``).
        block_length: cut episodes into blocks of this many steps (``None``: only when the
            store has fewer than 20 episodes, e.g. one long recording).
        balance: ``weights``: weigh safe and unsafe train labels 1:1 per horizon in the
            loss; ``resample``: draw train windows with replacement by weights that
            balance every horizon's classes at once (``resample_weights``), losses
            unweighted; ``none``. Early stopping's loss is class-weighted under both (the
            objective the balanced training targets).
    """

    def __init__(self, root: str | None = None, window: int = 4, horizons: list[int] = (30, 60, 90),
                 label: LabelMode = "at", splits: tuple[float, float, float, float] = (
                     0.55, 0.15, 0.15, 0.15), stop_fraction: float = 0.2,
                 block_length: int | None = None,
                 balance: Literal["weights", "resample", "none"] | bool = "weights",
                 batch_size: int = 64,
                 num_workers: int = 0, seed: int = 0) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.root, self.window, self.horizons = root, window, list(horizons)
        self.label, self.splits = label, tuple(splits)
        self.balance = {True: "weights", False: "none"}.get(balance, balance) \
            if isinstance(balance, bool) else balance
        if self.balance not in ("weights", "resample", "none"):
            raise ConfigError(f"data.balance must be weights, resample or none, got {balance!r}")
        self.stop_fraction, self.block_length = stop_fraction, block_length
        self.batch_size, self.num_workers, self.seed = batch_size, num_workers, seed
        self.datasets: dict[str, WindowDataset] = {}
        #: mean and sd of the train episodes' true states (None: none recorded)
        self.state_scale: tuple[np.ndarray, np.ndarray] | None = None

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

    @property
    def gap(self) -> int:
        """Steps a window reads: its m frames and its longest horizon."""
        return self.window + max(self.horizons)

    def setup(self, stage: str | None = None) -> None:
        if self.datasets:
            return
        if not self.horizons or min(self.horizons) < 1:
            raise DataError(f"data.horizons must be integers >= 1, got {self.horizons}")
        store = self.store
        store.verify()  # a deleted or truncated episode is named, not trained without
        self.names = store.names()
        if not self.names:
            raise DataError(f"the episode store {store.root} holds no episodes; collect first")
        eps = [store.load(n) for n in self.names]
        self.safe = [np.asarray(e.safe) for e in eps]
        self.ends = [str(e.meta.get("end", "end_of_recording")) for e in eps]
        roles = [str(e.meta.get("role", "any")) for e in eps]
        lengths = [len(s) for s in self.safe]
        self.units = make_units(lengths, self.gap, self.block_length, roles)
        self.unit_split = assign_splits(self.units, self.splits, self.stop_fraction, self.seed)
        self._steps = step_splits(lengths, self.units, self.unit_split, self.gap)
        self.episode_splits = {
            name: np.unique([u.episode for u, s in zip(self.units, self.unit_split, strict=True)
                             if s == i]) for i, name in enumerate(SPLITS)}
        windows = build_windows(self.safe, self.window, self.horizons, self.label, self.ends)
        self.state_scale = self._state_scale(eps)
        self.datasets = self._split(windows)

    def _state_scale(self, eps) -> tuple[np.ndarray, np.ndarray] | None:
        """Mean and sd of the true states of the train episodes (a variable that never
        changes keeps sd 1); None when the store records none that changes (a real car's
        tubs, whose state fields stay 0)."""
        train = self.episode_splits["train"]
        states = [np.asarray(eps[e].states, np.float64) for e in train]
        states = [x for x in states if x.ndim == 2 and x.size]
        if not states:
            return None
        x = np.concatenate(states)
        sd = x.std(0)
        if not (sd > 0).any():
            return None
        return x.mean(0), np.where(sd > 0, sd, 1.0)

    def units_in(self, split: str) -> int:
        """How many independent units (episodes or blocks) a split has."""
        self.setup()
        return int((self.unit_split == SPLITS.index(split)).sum())

    def cache_key(self) -> dict:
        """What decides the samples every stage trains on (part of each stage's cache key)."""
        # a decoded tub store is named by its tubs' content digest (its manifest lists
        # only the tub paths): the name tells re-recorded tubs apart
        return {"store": self.store.manifest.get("config"), "episodes": self.names,
                "store_name": Path(self.root).name,
                "window": self.window, "horizons": self.horizons, "label": self.label,
                "splits": self.splits, "seed": self.seed, "stop_fraction": self.stop_fraction,
                "block_length": self.block_length, "balance": self.balance,
                "labels": "censored/1"}

    def summary(self) -> dict[str, float]:
        """Units per split and, per split and horizon, known windows and unsafe fraction."""
        self.setup()
        out: dict[str, float] = {}
        for name, ds in self.datasets.items():
            out[f"data/units_{name}"] = float(self.units_in(name))
            w = ds.windows
            known, y = w.known[ds.indices], w.labels[ds.indices]
            for j, k in enumerate(w.horizons):
                n = int(known[:, j].sum())
                out[f"data/windows_{name}_k{k}"] = float(n)
                out[f"data/unsafe_fraction_{name}_k{k}"] = (
                    float(1 - y[known[:, j], j].mean()) if n else float("nan"))
        return out

    def _split(self, windows: Windows) -> dict[str, WindowDataset]:
        split, unit = window_splits(windows.episode, windows.end, windows.window,
                                    max(self.horizons), *self._steps)
        out = {}
        weights = None
        for i, name in enumerate(SPLITS):
            idx = np.flatnonzero(split == i)
            if len(idx) == 0:
                raise DataError(f"the {name} split has no windows; collect more or longer "
                                "episodes, or set data.block_length")
            if name == "train" and self.balance != "none":
                weights = self._train_weights(windows, idx)
            ds = WindowDataset(self.root, self.names, windows, idx)
            ds.groups, ds.split = unit[idx], name
            ds.weights = weights if name in ("train", "stop") else None
            ds.state_scale = self.state_scale if name in ("train", "stop") else None
            if name == "train" and self.balance == "resample":
                ds.sample_weights = resample_weights(windows.labels[idx], windows.known[idx])
                ds.weights = None
            out[name] = ds
        return out

    @staticmethod
    def _train_weights(windows: Windows, idx: np.ndarray) -> np.ndarray:
        """Per-horizon class weights of the train split; a clear error when no horizon has
        both classes, a warning for a horizon that lacks one."""
        known, y = windows.known[idx], windows.labels[idx]
        missing = {}
        for j, k in enumerate(windows.horizons):
            yj = y[known[:, j], j]
            if len(yj) == 0 or yj.min() == yj.max():
                missing[k] = "unsafe" if len(yj) and yj.min() == 1 else "safe"
        if len(missing) == len(windows.horizons):
            raise DataError(
                f"the train split has no {set(missing.values())} samples at any horizon "
                f"{list(windows.horizons)}; add perturbed controllers (collect.controllers "
                "noise/epsilon) or more episodes")
        if missing:
            warnings.warn(f"the train split lacks a class at horizon(s) {missing}: those "
                          "horizons train unbalanced; collect more varied episodes", stacklevel=3)
        return class_weights(y, known)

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
        windows = build_windows(self.safe, length, [0], self.label, self.ends)
        out = self._split(windows)
        for ds in out.values():
            ds.latent_dir = None if latent_dir is None else str(latent_dir)
        return out

    def loader(self, dataset: WindowDataset, shuffle: bool) -> DataLoader:
        """A loader of ``dataset``; a shuffled one of a resampled train split draws its
        items by their balancing weights (with replacement, seeded)."""
        sampler = None
        if shuffle and dataset.sample_weights is not None:
            sampler = WeightedRandomSampler(
                torch.as_tensor(dataset.sample_weights, dtype=torch.double), len(dataset),
                replacement=True, generator=torch.Generator().manual_seed(self.seed))
        return DataLoader(dataset, batch_size=self.batch_size,
                          shuffle=shuffle and sampler is None, sampler=sampler,
                          num_workers=self.num_workers, persistent_workers=self.num_workers > 0)

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        self.setup()
        return self.loader(self.datasets[split], shuffle)

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", True)

    def val_dataloader(self) -> DataLoader:
        """Lightning's validation loop: the ``stop`` split (early stopping, checkpoints).
        Never the conformal ``val`` split, which only the bounds read."""
        return self.stop_dataloader()

    def stop_dataloader(self) -> DataLoader:
        """The early-stopping split."""
        return self._loader("stop", False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", False)

    def cal_dataloader(self) -> DataLoader:
        """The calibration split (for fitting calibrators, never for reporting)."""
        return self._loader("cal", False)

    def bounds_dataloader(self) -> DataLoader:
        """The ``val`` split: conformal bounds are fitted on it and on nothing else."""
        return self._loader("val", False)
