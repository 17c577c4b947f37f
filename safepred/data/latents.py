"""Latent caching: encode every frame of the store once per trained encoder.

``<cache>/ep_000000.npy`` holds the (T, D) float32 latents of one episode (and
``ep_000000.codes.npy`` the (T, tokens) codes of a VQ-VAE). The folder is written under a
temporary name and renamed when complete.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
from filelock import FileLock
from tqdm.auto import tqdm

from safepred.atomic import atomic_path
from safepred.data.store import EpisodeStore

Encoder = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray | None]]


def cache_latents(store: EpisodeStore, encode: Encoder, out: str | Path, batch: int = 256,
                  progress: bool = True) -> Path:
    """Encode all frames with ``encode(uint8 (B,H,W,3)) -> (latents, codes|None)``."""
    out = Path(out)
    if _intact(out):
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    # two runs (or DDP ranks) with one encoder: the second waits and reuses the first's cache
    with FileLock(str(out.with_name(f".{out.name}.lock"))):
        if not _intact(out):
            _cache(store, encode, out, batch, progress)
    return out


def _intact(out: Path) -> bool:
    """Whether a complete cache lies at ``out`` with every file of the size it was written
    with (``DONE`` records them); a damaged one is named in one line and rebuilt."""
    done = out / "DONE"
    if not done.is_file():
        return False
    try:
        sizes = json.loads(done.read_text())
    except json.JSONDecodeError:
        return True  # a cache of an earlier version: no sizes to check
    bad = [n for n, size in sizes.items()
           if not (out / n).is_file() or (out / n).stat().st_size != size]
    if bad:
        print(f"[safepred] latent cache {out}: {bad[0]} is damaged or missing"
              f"{f' (and {len(bad) - 1} more)' if len(bad) > 1 else ''}; encoding again",
              flush=True)
        done.unlink()
        return False
    return True


def _cache(store: EpisodeStore, encode: Encoder, out: Path, batch: int, progress: bool) -> None:
    # replace_folder: an ``out`` without DONE is an incomplete leftover of a writer that died
    with atomic_path(out, replace_folder=True) as tmp:
        tmp.mkdir()
        for name in tqdm(store.names(), desc="cache latents", disable=not progress):
            images = store.load(name).images
            lat, codes = [], []
            for start in range(0, len(images), batch):
                z, c = encode(np.asarray(images[start : start + batch]))
                lat.append(z)
                if c is not None:
                    codes.append(c)
            np.save(tmp / f"{name}.npy", np.concatenate(lat).astype(np.float32))
            if codes:
                np.save(tmp / f"{name}.codes.npy", np.concatenate(codes).astype(np.int64))
        sizes = {p.name: p.stat().st_size for p in sorted(tmp.iterdir())}
        (tmp / "DONE").write_text(json.dumps(sizes))


def load_latents(folder: str | Path, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Latents (and codes, if any) of one episode, read into memory: they are the compact
    form of the frames (a few KB per step at most), and a memory map per episode would hold
    a file open for as long as a dataset lives (thousands of episodes exhaust a default
    limit of open files)."""
    folder = Path(folder)
    lat = np.load(folder / f"{name}.npy")
    cpath = folder / f"{name}.codes.npy"
    return lat, (np.load(cpath) if cpath.is_file() else None)
