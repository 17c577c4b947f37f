"""The episode store: one folder per episode of memory-mappable ``.npy`` arrays.

```
<root>/manifest.json            provenance: system, config, shapes, package version
<root>/episodes/ep_000000/      images.npy (T,H,W,3) uint8, actions.npy (T,A) float32,
                                states.npy (T,S) float32, safe.npy (T,) uint8, meta.json
```

Each episode is written under a temporary name and renamed when complete, so a crash
never leaves a half-written episode that reads as valid.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from safepred import __version__
from safepred.atomic import atomic_path, remove_stale, write_json_atomic
from safepred.errors import DataError

#: the file that records a complete store's episodes and file sizes (``seal``)
SEAL = "sealed.json"


def content_hash(path: Path) -> str:
    """The BLAKE2b (128-bit) digest of a file, in hex."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, lambda: hashlib.blake2b(digest_size=16)).hexdigest()
FORMAT = "safepred-episodes/1"
ARRAYS = {"images": np.uint8, "actions": np.float32, "states": np.float32, "safe": np.uint8}


@dataclass
class Episode:
    """One recorded episode: frames, actions, true states and safety flags."""

    images: np.ndarray
    actions: np.ndarray
    states: np.ndarray
    safe: np.ndarray
    meta: dict[str, Any]

    def __len__(self) -> int:
        return len(self.safe)


class EpisodeStore:
    """A folder of episodes for one system. Use ``create`` or ``open``."""

    def __init__(self, root: str | Path, manifest: dict[str, Any]) -> None:
        self.root = Path(root)
        self.manifest = manifest
        self.episodes_dir = self.root / "episodes"

    @classmethod
    def create(cls, root: str | Path, manifest: dict[str, Any]) -> EpisodeStore:
        """Create a store, or reopen one whose provenance ``config`` is the same.

        Raises:
            DataError: the folder holds a store made with a different config.
        """
        root = Path(root)
        if (root / "manifest.json").exists():
            store = cls.open(root)
            # where the data lie is not what they are: a moved root is the same data
            old = {k: v for k, v in (store.manifest.get("config") or {}).items() if k != "root"}
            new = {k: v for k, v in (manifest.get("config") or {}).items() if k != "root"}
            if json.dumps(old, sort_keys=True, default=str) != json.dumps(
                new, sort_keys=True, default=str
            ):
                diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
                raise DataError(
                    f"{root} already holds episodes collected with a different config "
                    f"(differs in {diff}); give the new config its own data root "
                    "(collect.root), and the episodes already there stay as they are"
                )
            return store
        (root / "episodes").mkdir(parents=True, exist_ok=True)
        full = {"format": FORMAT, "package_version": __version__, "created_at": time.time()}
        full.update(manifest)
        write_json_atomic(root / "manifest.json", full)
        return cls(root, full)

    @classmethod
    def open(cls, root: str | Path) -> EpisodeStore:
        """Open an existing store, removing leftovers of interrupted writes."""
        root = Path(root)
        mpath = root / "manifest.json"
        if not mpath.is_file():
            raise DataError(
                f"no episode store at {root} ({mpath} missing); run "
                "`python -m safepred.collect --config conf/<system>.yaml` first"
            )
        try:
            manifest = json.loads(mpath.read_text())
        except json.JSONDecodeError as exc:
            raise DataError(f"{mpath} is corrupt: {exc}") from exc
        if manifest.get("format") != FORMAT:
            raise DataError(f"{mpath} is not a {FORMAT} manifest")
        store = cls(root, manifest)
        store.episodes_dir.mkdir(exist_ok=True)
        remove_stale(store.episodes_dir, ".tmp-")
        return store

    def seal(self) -> None:
        """Record the complete store: every episode's files, their sizes and a content
        hash of each (``verify`` then names any episode that is later deleted, truncated,
        grown or changed in place)."""
        sizes, hashes = {}, {}
        for name in self.names():
            files = sorted((self.episodes_dir / name).iterdir())
            sizes[name] = {p.name: p.stat().st_size for p in files}
            hashes[name] = {p.name: content_hash(p) for p in files}
        write_json_atomic(self.root / SEAL, {"episodes": sizes, "blake2b": hashes})

    def verify(self, content: bool = True) -> None:
        """Check the store against its seal (a store without one is not checked): every
        episode there, every file of its size and, with ``content``, of its content
        (a flipped bit is found; about a second per GB).

        Raises:
            DataError: an episode the seal lists is missing, or one of its files has
                another size or content than when it was written.
        """
        path = self.root / SEAL
        if not path.is_file():
            return
        try:
            seal = json.loads(path.read_text())
            sealed = seal["episodes"]
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise DataError(f"{path} is corrupt ({exc}); delete it and collect again") from None
        missing = sorted(set(sealed) - set(self.names()))
        if missing:
            raise DataError(
                f"the episode store {self.root} lacks {len(missing)} of the {len(sealed)} "
                f"episodes it was written with ({', '.join(missing[:3])}"
                f"{', ...' if len(missing) > 3 else ''}): deleted or moved? Restore them, or "
                f"delete {self.root} and collect again")
        hashes = seal.get("blake2b", {}) if content else {}
        for name, files in sealed.items():
            for file, size in files.items():
                f = self.episodes_dir / name / file
                now = f.stat().st_size if f.is_file() else -1
                if now != size:
                    raise DataError(
                        f"{f} has {'gone' if now < 0 else f'{now} bytes'} where it was written "
                        f"with {size}: damaged; delete {self.episodes_dir / name} and collect "
                        "again")
                want = hashes.get(name, {}).get(file)
                if want is not None and content_hash(f) != want:
                    raise DataError(
                        f"{f} has changed since it was written (its content hash differs from "
                        f"the seal's; same size): damaged; delete {self.episodes_dir / name} "
                        "and collect again")

    def names(self) -> list[str]:
        """Names of the complete episodes, in order."""
        return sorted(p.name for p in self.episodes_dir.glob("ep_*") if p.is_dir())

    def __len__(self) -> int:
        return len(self.names())

    def has(self, index: int) -> bool:
        return (self.episodes_dir / f"ep_{index:06d}").is_dir()

    def write_episode(self, index: int, episode: Episode) -> Path:
        """Write one episode atomically; refuses to overwrite an existing one."""
        final = self.episodes_dir / f"ep_{index:06d}"
        if final.exists():
            raise DataError(f"episode {final} already exists")
        self._check(episode, str(final))
        with atomic_path(final) as tmp:
            tmp.mkdir()
            for name, dtype in ARRAYS.items():
                np.save(tmp / f"{name}.npy",
                        np.ascontiguousarray(getattr(episode, name), dtype=dtype))
            meta = dict(episode.meta, length=len(episode))
            (tmp / "meta.json").write_text(json.dumps(meta, sort_keys=True, default=str))
        return final

    def load(self, name: str | int, mmap: bool = True) -> Episode:
        """Load one episode, validating shapes and dtypes. With ``mmap`` (the default) the
        frames are memory-mapped (one open file per episode while the episode is alive); the
        small arrays are always read into memory, so they hold no file open."""
        if isinstance(name, int):
            name = f"ep_{name:06d}"
        folder = self.episodes_dir / name
        if not folder.is_dir():
            raise DataError(f"episode {folder} does not exist")
        arrays = {}
        for key, dtype in ARRAYS.items():
            path = folder / f"{key}.npy"
            try:
                arr = np.load(path, mmap_mode="r" if mmap and key == "images" else None)
            except FileNotFoundError as exc:
                raise DataError(f"{path} is missing; delete {folder} and collect again") from exc
            except ValueError as exc:
                raise DataError(f"{path} is corrupt ({exc}); delete {folder}") from exc
            if arr.dtype != dtype:
                raise DataError(f"{path} has dtype {arr.dtype}, expected {np.dtype(dtype)}")
            arrays[key] = arr
        try:
            meta = json.loads((folder / "meta.json").read_text())
        except (FileNotFoundError, json.JSONDecodeError) as exc:
            raise DataError(f"{folder / 'meta.json'} is missing or corrupt") from exc
        ep = Episode(meta=meta, **arrays)
        self._check(ep, str(folder))
        return ep

    def _check(self, ep: Episode, where: str) -> None:
        n = len(ep.safe)
        for key in ("images", "actions", "states"):
            if len(getattr(ep, key)) != n:
                raise DataError(f"{where}: {key} has {len(getattr(ep, key))} rows, safe has {n}")
        shape = self.manifest.get("image_shape")
        if shape is not None and list(ep.images.shape[1:]) != list(shape):
            raise DataError(
                f"{where}: images have shape {list(ep.images.shape[1:])}, the store's manifest "
                f"says {shape}"
            )
        if ep.images.ndim != 4 or ep.images.shape[-1] != 3:
            raise DataError(f"{where}: images must be (T, H, W, 3), got {ep.images.shape}")
        safe = np.asarray(ep.safe)
        if safe.size and safe.max() > 1:
            step = int(np.flatnonzero(safe > 1)[0])
            raise DataError(f"{where}: safe holds {int(safe[step])} at step {step}; safety labels "
                            "are 0 (unsafe) or 1 (safe)")
        actions = np.asarray(ep.actions)
        if not np.isfinite(actions).all():
            step = int(np.flatnonzero(~np.isfinite(actions).all(axis=tuple(
                range(1, actions.ndim))))[0])
            raise DataError(f"{where}: actions hold NaN or inf at step {step}; delete the "
                            "episode and collect it again")

    def episodes(self, mmap: bool = True) -> list[Episode]:
        """All complete episodes, memory-mapped."""
        return [self.load(n, mmap=mmap) for n in self.names()]
