"""Appearance views: the training frames drawn again under appearances never recorded.

A simulator can draw a recorded moment of a drive anew under another palette, light and
texture (``System.appearance_views``). The invariance stage (``tasks.stages.INVARIANCE``)
trains the encoder to give each such view the latent its trained self gives the recorded
frame, so that a new track palette reaches the predictor as the familiar look would.

``render_views`` draws every frame of the train and stop episodes under ``per_frame`` of
``count`` training appearances (seeds drawn from ``seed``; the randomized appearance of
an evaluation episode is drawn from that episode's own seed, out of 2^31 - 2, so the two
share a palette with probability about ``count`` / 2^31 per episode). The views are
cached once per store and setting, one ``.npy`` of (T, V, S, S, 3) uint8 per episode
beside the appearance of each view (T, V), each written to disk as it is drawn, under a
temporary name.
``ViewDataset`` serves (view, recorded frame, the recorded frame's latent) triples, and
``AppearanceBatches`` batches them one appearance at a time: the stage standardises each
batch by its own statistics, as a monitor adapting its normalisation does on a stream
under one palette.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler
from tqdm.auto import tqdm

from safepred.atomic import atomic_path
from safepred.data.datamodule import uint8_to_chw
from safepred.data.latents import load_latents
from safepred.data.store import EpisodeStore

#: (frames, states, state_names, appearance, steps) -> views: ``System.appearance_views``
Render = Callable[[np.ndarray, np.ndarray, list[str], int, np.ndarray], np.ndarray]


def training_appearances(count: int, seed: int) -> np.ndarray:
    """``count`` appearance seeds (never 0, the recorded look) drawn from ``seed``."""
    if count < 1:
        raise ValueError(f"the invariance stage needs at least one appearance, got {count}")
    return np.random.default_rng([seed, 0x5AFE]).choice(2**31 - 2, count, replace=False) + 1


def render_views(store: EpisodeStore, names: list[str], render: Render, count: int,
                 per_frame: int, out: Path, seed: int = 0, progress: bool = True) -> Path:
    """Draw every frame of episodes ``names`` under ``per_frame`` distinct appearances of
    ``count`` (module doc) into ``out``; a folder already complete is reused."""
    done = out / "DONE"
    if done.is_file():
        return out
    if not 1 <= per_frame <= count:
        raise ValueError(f"views per frame must be in [1, {count}] (the appearances), "
                         f"got {per_frame}")
    out.mkdir(parents=True, exist_ok=True)
    appearances = training_appearances(count, seed)
    rng = np.random.default_rng([seed, 0x71E5])
    state_names = list(store.manifest.get("state_names", []))
    lengths = {n: len(store.load(n)) for n in names}
    # which appearance each (step, view) of each episode gets: distinct per frame
    chosen = {n: np.stack([rng.choice(count, per_frame, replace=False) for _ in range(t)])
              for n, t in lengths.items()}
    with ExitStack() as parts:
        # written to disk as they are drawn (every view at once would not fit in memory at
        # paper scale), each episode's under a temporary name until all are drawn
        views = {n: np.lib.format.open_memmap(parts.enter_context(atomic_path(out / f"{n}.npy")),
                                              "w+", np.uint8,
                                              (t, per_frame, *store.manifest["image_shape"]))
                 for n, t in lengths.items()}
        # one appearance at a time: a simulator builds its world's texture once per appearance
        for a in tqdm(range(count), desc="render views", disable=not progress):
            for n in names:
                steps, slots = np.nonzero(chosen[n] == a)
                if len(steps):  # the frames stay memory-mapped: a renderer reads few or none
                    ep = store.load(n)
                    views[n][steps, slots] = render(ep.images, ep.states, state_names,
                                                    int(appearances[a]), steps)
        for v in views.values():
            v.flush()
        del views
    for n in names:
        with atomic_path(out / f"{n}.appearance.npy") as part, open(part, "wb") as f:
            np.save(f, appearances[chosen[n]])
    done.write_text("\n".join(names))
    return out


class ViewDataset(Dataset):
    """Items: ``views`` (3, S, S) float, the recorded frame ``images`` (3, S, S) and its
    cached latent ``target`` (D,), one per (episode, step, view). The latents are read
    into memory; views and frames are read item by item, so no file stays open."""

    sample_weights = None  # drawn uniformly (``SequenceDataModule.loader``)

    def __init__(self, root: str | Path, names: list[str], views_dir: str | Path,
                 latent_dir: str | Path) -> None:
        store = EpisodeStore.open(root)
        views_dir = Path(views_dir)
        self._views = [str(views_dir / f"{n}.npy") for n in names]
        self._frames = [str(store.episodes_dir / n / "images.npy") for n in names]
        self._latents = [load_latents(latent_dir, n)[0] for n in names]
        shapes = [np.load(v, mmap_mode="r").shape[:2] for v in self._views]
        self._per_frame = [s[1] for s in shapes]
        self._start = np.concatenate([[0], np.cumsum([t * v for t, v in shapes])])
        #: the appearance of every item's view, in item order
        self.appearances = np.concatenate(
            [np.load(views_dir / f"{n}.appearance.npy").ravel() for n in names]) \
            if names else np.zeros(0, np.int64)

    def __len__(self) -> int:
        return int(self._start[-1])

    def __getitem__(self, j: int) -> dict[str, torch.Tensor]:
        e = int(np.searchsorted(self._start, j, side="right") - 1)
        t, v = divmod(j - int(self._start[e]), self._per_frame[e])
        view = np.array(np.load(self._views[e], mmap_mode="r")[t, v])
        frame = np.array(np.load(self._frames[e], mmap_mode="r")[t])
        return {"views": uint8_to_chw(view), "images": uint8_to_chw(frame),
                "target": torch.from_numpy(np.array(self._latents[e][t], np.float32))}


class AppearanceBatches(Sampler[list[int]]):
    """Batches of items that share one appearance (``batch_size`` at most), in a new
    shuffled order every epoch when ``shuffle`` (seeded), else in a fixed one."""

    def __init__(self, appearances: np.ndarray, batch_size: int, shuffle: bool,
                 seed: int = 0) -> None:
        self.batch_size, self.shuffle, self.seed, self.epoch = batch_size, shuffle, seed, 0
        self.groups = [np.flatnonzero(appearances == a) for a in np.unique(appearances)]

    def _batches(self, rng: np.random.Generator | None) -> list[list[int]]:
        out = []
        for idx in self.groups:
            idx = rng.permutation(idx) if rng is not None else idx
            out += [idx[i:i + self.batch_size].tolist()
                    for i in range(0, len(idx), self.batch_size)]
        if rng is not None:
            out = [out[i] for i in rng.permutation(len(out))]
        return out

    def __iter__(self):
        rng = np.random.default_rng([self.seed, self.epoch]) if self.shuffle else None
        self.epoch += 1
        return iter(self._batches(rng))

    def __len__(self) -> int:
        return sum(-(-len(g) // self.batch_size) for g in self.groups)


def view_episodes(dm) -> dict[str, list[str]]:
    """The episodes whose frames the invariance stage trains (``train``) and stops early
    (``stop``) on: those of the data module's train and stop splits, less any episode a
    block of which lies in cal, val or test (those are touched by nothing but their own
    use)."""
    dm.setup()
    split = dm.episode_splits
    held = set().union(*(set(split[s].tolist()) for s in ("cal", "val", "test")))
    return {s: [dm.names[e] for e in split[s] if e not in held] for s in ("train", "stop")}
