"""Read and write donkeycar Tub v2 folders (the format of donkeycar 5.x ``parts/tub_v2.py``).

A tub is written into a temporary sibling folder and renamed when closed, so an
interrupted recording never leaves a tub that reads as complete.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from safepred.atomic import remove_stale, tmp_name
from safepred.errors import DataError

IMAGE_TYPES = ("image_array", "gray16_array")


def image_file_name(index: int, key: str, ext: str = ".jpg") -> str:
    """donkeycar's image name: ``f"{index}_{key with / as _}_.jpg"``."""
    return "_".join([str(index), key.replace("/", "_"), ext])


class TubWriter:
    """Write records to a new Tub v2 folder.

    Args:
        path: the tub folder to create (must not exist yet).
        inputs: record keys, e.g. ``["cam/image_array", "user/angle"]``.
        types: their donkeycar types, e.g. ``["image_array", "float"]``.
        metadata: user metadata stored in the manifest's third line.
        max_catalog_len: records per catalog file (donkeycar's default is 1000).
    """

    def __init__(
        self,
        path: str | Path,
        inputs: list[str],
        types: list[str],
        metadata: dict[str, Any] | None = None,
        max_catalog_len: int = 1000,
        session_number: int = 0,
    ) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise DataError(f"tub {self.path} already exists; choose a new folder or delete it")
        if len(inputs) != len(types):
            raise DataError("a tub needs one type per input key")
        # an open/close object, so no ``atomic_path`` block: its naming and stale cleanup
        remove_stale(self.path.parent, f".tmp-{self.path.name}-")
        self.tmp = tmp_name(self.path)
        (self.tmp / "images").mkdir(parents=True)
        self.inputs, self.types = list(inputs), list(types)
        self.input_types = dict(zip(inputs, types, strict=True))
        self.metadata = dict(metadata or {})
        self.max_len = max_catalog_len
        self.created_at = time.time()
        self.session_id = f"{time.strftime('%y-%m-%d')}_{session_number}"
        self.session_number = session_number
        self.index = 0
        self.deleted: set[int] = set()
        self.catalogs: list[dict[str, Any]] = []
        self._catalog_file = None

    def _new_catalog(self) -> None:
        if self._catalog_file is not None:
            self._catalog_file.close()
        name = f"catalog_{len(self.catalogs)}.catalog"
        self.catalogs.append(
            {"name": name, "start_index": self.index, "line_lengths": [], "created_at": time.time()}
        )
        self._catalog_file = open(self.tmp / name, "w", newline="\n")

    def write(self, record: dict[str, Any]) -> int:
        """Write one record; image values are uint8 arrays (saved as JPEG). Returns its index."""
        if self._catalog_file is None or (self.index > 0 and self.index % self.max_len == 0):
            self._new_catalog()
        contents: dict[str, Any] = {}
        for key, value in record.items():
            if value is None or key not in self.input_types:
                continue
            kind = self.input_types[key]
            if kind == "float":
                contents[key] = float(value)
            elif kind == "int":
                contents[key] = int(value)
            elif kind == "boolean":
                contents[key] = bool(value)
            elif kind == "str":
                contents[key] = str(value)
            elif kind == "nparray":
                contents[key] = np.asarray(value).tolist()
            elif kind in ("list", "vector"):
                contents[key] = list(value)
            elif kind == "image_array":
                name = image_file_name(self.index, key)
                Image.fromarray(np.uint8(value)).save(self.tmp / "images" / name)
                contents[key] = name
            elif kind == "gray16_array":
                name = image_file_name(self.index, key, ".png")
                Image.fromarray(np.uint16(value)).save(self.tmp / "images" / name)
                contents[key] = name
            else:
                raise DataError(f"unknown tub type {kind!r} for key {key!r}")
        contents["_timestamp_ms"] = int(round(time.time() * 1000))
        contents["_index"] = self.index
        contents["_session_id"] = self.session_id
        line = json.dumps(contents, allow_nan=False, sort_keys=True) + "\n"
        self._catalog_file.write(line)
        self.catalogs[-1]["line_lengths"].append(len(line))
        self.index += 1
        return self.index - 1

    def delete(self, indexes: list[int]) -> None:
        """Soft-delete records (they stay on disk, listed in ``deleted_indexes``)."""
        self.deleted.update(int(i) for i in indexes)

    def close(self) -> Path:
        """Write the manifests and move the finished tub into place."""
        if self._catalog_file is None:
            self._new_catalog()
        self._catalog_file.close()
        for cat in self.catalogs:
            stem = cat["name"].rsplit(".", 1)[0]
            manifest = {
                "created_at": cat["created_at"],
                "line_lengths": cat["line_lengths"],
                "path": f"{stem}.catalog_manifest",
                "start_index": cat["start_index"],
            }
            (self.tmp / f"{stem}.catalog_manifest").write_text(
                json.dumps(manifest, allow_nan=False, sort_keys=True) + "\n"
            )
        manifest_meta = {"created_at": self.created_at}
        if self.index > 0:
            manifest_meta["sessions"] = {
                "all_full_ids": [self.session_id],
                "last_id": self.session_number,
                "last_full_id": self.session_id,
            }
        catalog_meta = {
            "paths": [c["name"] for c in self.catalogs],
            "current_index": self.index,
            "max_len": self.max_len,
            "deleted_indexes": sorted(self.deleted),
        }
        lines = [self.inputs, self.types, self.metadata, manifest_meta, catalog_meta]
        (self.tmp / "manifest.json").write_text("".join(json.dumps(v) + "\n" for v in lines))
        os.replace(self.tmp, self.path)
        return self.path

    def __enter__(self) -> TubWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            if self._catalog_file is not None:
                self._catalog_file.close()
            shutil.rmtree(self.tmp, ignore_errors=True)


class TubReader:
    """Read a Tub v2 folder: records in catalog order, deleted indexes skipped.

    Raises ``DataError`` naming the file for a missing folder or manifest, a corrupt
    manifest or catalog line, or (when loading) a missing image.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise DataError(f"tub folder {self.path} does not exist; check the data path")
        mpath = self.path / "manifest.json"
        if not mpath.is_file():
            legacy = any(self.path.glob("record_*.json"))
            fix = " (this is a Tub v1; convert it with donkeycar's `donkey tubclean`)" if legacy \
                else ""
            raise DataError(f"{mpath} is missing: {self.path} is not a Tub v2 folder{fix}")
        lines = [ln for ln in mpath.read_text().splitlines() if ln.strip()]
        if len(lines) < 5:
            raise DataError(f"{mpath} must hold 5 JSON lines, found {len(lines)}")
        try:
            self.inputs, self.types, self.metadata, self.manifest_metadata, cat = (
                json.loads(ln) for ln in lines[:5]
            )
        except json.JSONDecodeError as exc:
            raise DataError(f"{mpath} has a corrupt line: {exc}") from exc
        images = self.path / "images"
        if images.is_symlink() or (images.exists()
                                   and not images.resolve().is_relative_to(self.path.resolve())):
            raise DataError(f"tub {self.path}: images/ is a link to {images.resolve()}, outside "
                            "the tub; a tub's images must lie in its own images/ folder (copy "
                            "them in)")
        self.input_types = dict(zip(self.inputs, self.types, strict=False))
        self.catalog_paths: list[str] = list(cat["paths"])
        root = self.path.resolve()
        for name in self.catalog_paths:
            if not (root / name).resolve().is_relative_to(root) or Path(name).is_absolute():
                raise DataError(f"{mpath} lists catalog {name!r} outside the tub folder; a "
                                "tub's catalogs must lie inside it")
        self.current_index: int = int(cat["current_index"])
        self.max_len: int = int(cat.get("max_len", 1000))
        self.deleted_indexes: set[int] = set(cat.get("deleted_indexes", []))

    def __len__(self) -> int:
        return self.current_index - len(self.deleted_indexes)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        counter = 0
        for name in self.catalog_paths:
            cpath = self.path / name
            if not cpath.is_file():
                raise DataError(f"catalog {cpath} listed in manifest.json is missing")
            with open(cpath, encoding="utf-8") as fh:
                for lineno, line in enumerate(fh, start=1):
                    if not line.strip():
                        continue
                    try:
                        record = json.loads(line)
                    except json.JSONDecodeError as exc:
                        raise DataError(
                            f"corrupt record in {cpath} line {lineno}: {exc}; remove or fix the "
                            "line, or mark its index deleted in manifest.json"
                        ) from exc
                    index = int(record.get("_index", counter))
                    counter += 1
                    if index in self.deleted_indexes:
                        continue
                    yield record

    def image_keys(self) -> list[str]:
        """The keys whose values are image files."""
        return [k for k, t in self.input_types.items() if t in IMAGE_TYPES]

    def load_image(self, record: dict[str, Any], key: str = "cam/image_array") -> np.ndarray:
        """The image of ``record[key]`` as an array (only from the tub's ``images/``)."""
        images = (self.path / "images").resolve()
        name = str(record[key])
        ipath = (images / name).resolve()
        if Path(name).is_absolute() or not ipath.is_relative_to(images):
            raise DataError(f"tub {self.path}: record {record.get('_index')} names image "
                            f"{name!r} outside {images}; a tub's images must lie in its images/ "
                            "folder")
        try:
            with Image.open(ipath) as im:
                return np.asarray(im.convert("RGB") if im.mode != "I;16" else im)
        except FileNotFoundError as exc:
            raise DataError(
                f"image {ipath} of record {record.get('_index')} is missing; restore it or "
                "mark the record deleted"
            ) from exc
        except OSError as exc:
            raise DataError(f"image {ipath} is corrupt: {exc}") from exc

    def content_hash(self) -> str:
        """A digest of the manifest, catalogs and image bytes: the tub's identity."""
        h = hashlib.blake2b(digest_size=16)
        for p in [self.path / "manifest.json", *(self.path / n for n in self.catalog_paths)]:
            h.update(p.name.encode())
            h.update(p.read_bytes())
        images = self.path / "images"
        if images.is_dir():
            for p in sorted(images.iterdir()):
                if p.is_file() and not p.is_symlink():
                    h.update(p.name.encode())
                    h.update(p.read_bytes())
        return h.hexdigest()


def read_label_csv(path: str | Path) -> dict[str, int]:
    """Read a ``Filename,Label`` CSV (1 = safe, 0 = unsafe) into {key: label}.

    donkeycar repeats image names in every tub, so a ``Filename`` may name its tub:
    ``tub_2023_04_18/images/12_cam_image_array_.jpg`` (or ``tub_2023_04_18/12_...jpg``) is
    keyed ``tub_2023_04_18/12_cam_image_array_.jpg``; a bare file name is keyed by itself
    (see ``label_of``). A key given twice is an error naming both lines.
    """
    p = Path(path)
    if not p.is_file():
        raise DataError(f"label CSV {p} does not exist")
    out: dict[str, int] = {}
    lines: dict[str, int] = {}
    with open(p, newline="") as fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames is None or not {"Filename", "Label"} <= set(reader.fieldnames):
            raise DataError(f"label CSV {p} must have the columns Filename,Label")
        for row_no, row in enumerate(reader, start=2):
            label = row["Label"].strip()
            if label not in ("0", "1"):
                raise DataError(f"{p} line {row_no}: Label must be 0 or 1, got {label!r}")
            parts = [x for x in Path(row["Filename"].strip()).parts if x not in ("images", "/")]
            key = "/".join(parts[-2:])
            if key in lines:
                raise DataError(f"{p} lines {lines[key]} and {row_no} both label {key!r}; keep "
                                "one row per image")
            out[key], lines[key] = int(label), row_no
    return out


def label_of(csv_labels: dict[str, int], tub: str, name: str) -> int | None:
    """The CSV label of image ``name`` of the tub folder named ``tub`` (None: no row)."""
    qualified = csv_labels.get(f"{tub}/{name}")
    return qualified if qualified is not None else csv_labels.get(name)
