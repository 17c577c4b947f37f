"""Decode Tub v2 folders once into the memory-mappable episode store.

The decoded store lives under ``<root>/store-<digest>`` where the digest covers the tubs'
content and the decoding settings, so a changed tub is decoded again and an unchanged one
never is. Each tub (each session within a tub) becomes one episode.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from filelock import FileLock
from tqdm.auto import tqdm

from safepred.atomic import atomic_path
from safepred.data.store import Episode, EpisodeStore
from safepred.errors import DataError
from safepred.systems.base import resize_frame
from safepred.systems.donkey.tub import TubReader, label_of, read_label_csv

STATE_KEYS = ("pos/pos_x", "pos/pos_y", "pos/pos_z", "pos/speed", "pos/cte")


@dataclass
class TubLabelConfig:
    """Where a real tub's safety label comes from.

    ``key`` with ``threshold``: safe iff |record[key]| <= threshold (e.g. ``pos/cte``).
    ``key`` with ``threshold: null``: the key holds 0/1. ``csv``: a ``Filename,Label`` file.
    """

    key: str = "pos/cte"
    threshold: float | None = 0.35
    csv: str | None = None


def record_label(record: dict[str, Any], label: TubLabelConfig, csv_labels: dict[str, int] | None,
                 where: str, tub: str = "") -> int:
    """The 0/1 safety label of one tub record (from a key, or a Filename,Label CSV; ``tub``
    is the tub folder's name, which a CSV row may give)."""
    if csv_labels is not None:
        name = record.get("cam/image_array")
        value = label_of(csv_labels, tub, name)
        if value is None:
            raise DataError(f"{where}: image {name} has no row in label CSV {label.csv}")
        return value
    if label.key not in record:
        raise DataError(
            f"{where}: record {record.get('_index')} has no key {label.key!r} for the safety "
            "label; set collect.label.key, or give a Filename,Label CSV as collect.label.csv"
        )
    value = float(record[label.key])
    if not np.isfinite(value):
        raise DataError(f"{where}: record {record.get('_index')} has {label.key} = {value}; a "
                        "non-finite label value is neither safe nor unsafe: fix or delete the "
                        "record (or label it in a Filename,Label CSV)")
    if label.threshold is None:
        if value not in (0.0, 1.0):
            raise DataError(f"{where}: {label.key} must be 0/1 without a threshold, got {value}")
        return int(value)
    return int(abs(value) <= label.threshold)


def record_action(record: dict[str, Any], where: str = "tub") -> list[float]:
    """[angle, throttle] the car drove with: the pilot's in autopilot modes, else the user's.

    Raises:
        DataError: the action is missing a number or is NaN/inf.
    """
    mode = record.get("user/mode", "user")
    prefix = "pilot" if mode in ("local", "local_angle") and "pilot/angle" in record else "user"
    angle = record.get(f"{prefix}/angle", record.get("user/angle", 0.0))
    throttle = record.get("pilot/throttle" if mode == "local" and "pilot/throttle" in record
                          else "user/throttle", 0.0)
    try:
        action = [float(angle), float(throttle)]
    except (TypeError, ValueError) as exc:
        raise DataError(f"{where}: record {record.get('_index')} has a non-numeric action "
                        f"({angle!r}, {throttle!r})") from exc
    if not np.isfinite(action).all():
        raise DataError(f"{where}: record {record.get('_index')} has a non-finite action "
                        f"(angle {angle}, throttle {throttle}); fix or delete the record")
    return action


def tub_sessions(reader: TubReader) -> dict[str, list[dict[str, Any]]]:
    """A tub's records grouped by recording session (each one episode), in order."""
    sessions: dict[str, list[dict[str, Any]]] = {}
    for rec in reader:
        sessions.setdefault(rec.get("_session_id", ""), []).append(rec)
    return sessions


def session_arrays(reader: TubReader, records: list[dict[str, Any]], image_size: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Frames resized to ``image_size`` (T, S, S, 3) and actions (T, 2) of one session."""
    images = np.stack([resize_frame(reader.load_image(r), image_size) for r in records])
    where = f"tub {reader.path}"
    return images, np.array([record_action(r, where) for r in records], np.float32)


def decode_tubs(tubs: list[str], root: str | Path, image_size: int, label,
                progress: bool = True) -> EpisodeStore:
    """Decode ``tubs`` into an episode store under ``root`` (reused if already decoded)."""
    readers = [TubReader(t) for t in tubs]
    for rd in readers:
        if len(rd) == 0:
            raise DataError(f"tub {rd.path} holds no records (none written, or all deleted); "
                            "record a drive into it or leave it out of collect.tubs")
    csv_labels = read_label_csv(label.csv) if label.csv else None
    if csv_labels is not None:
        _check_csv(csv_labels, readers, label.csv)
    h = hashlib.blake2b(digest_size=10)
    for rd in readers:
        h.update(rd.content_hash().encode())
    h.update(repr((image_size, label.key, label.threshold)).encode())
    if label.csv:
        h.update(Path(label.csv).read_bytes())
    target = Path(root) / f"store-{h.hexdigest()}"
    if _complete(target):
        return EpisodeStore.open(target)
    # two runs decoding the same tubs: the second waits for the first and reuses its store
    # hidden, so that a glob for store-* finds stores only
    with FileLock(str(target.with_name(f".{target.name}.lock"))):
        if not _complete(target):
            _decode(readers, target, image_size, label, csv_labels, tubs, progress)
    return EpisodeStore.open(target)


def _check_csv(csv_labels: dict[str, int], readers: list[TubReader], csv: str) -> None:
    """Every CSV row names an image of exactly one tub."""
    tubs_of: dict[str, set[str]] = {}
    for rd in readers:
        for r in rd:
            name = r.get("cam/image_array")
            tubs_of.setdefault(name, set()).add(rd.path.name)
            tubs_of.setdefault(f"{rd.path.name}/{name}", set()).add(rd.path.name)
    unknown = sorted(k for k in csv_labels if k not in tubs_of)
    if unknown:
        raise DataError(f"label CSV {csv} names {len(unknown)} image(s) found in no tub, e.g. "
                        f"{unknown[:3]}; check the tub paths or the CSV")
    for key in csv_labels:
        if "/" not in key and len(tubs_of[key]) > 1:
            raise DataError(
                f"label CSV {csv}: {key!r} is an image of several tubs "
                f"{sorted(tubs_of[key])}; name its tub in Filename, e.g. "
                f"{sorted(tubs_of[key])[0]}/{key}")


def _complete(target: Path) -> bool:
    return (target / "manifest.json").is_file() and (target / "DONE").is_file()


def _decode(readers, target: Path, image_size: int, label, csv_labels, tubs, progress) -> None:
    """Decode into a temporary folder of this process, then rename it into place."""
    manifest = {"system": "donkey", "state_names": list(STATE_KEYS), "action_dim": 2,
                "image_shape": [image_size, image_size, 3], "tubs": [str(t) for t in tubs],
                "label_source": f"csv {label.csv}" if label.csv else
                f"{label.key} threshold {label.threshold}",
                "config": {"tubs": [str(t) for t in tubs], "image_size": image_size}}
    # replace_folder: a ``target`` without DONE is an incomplete leftover of a writer that died
    with atomic_path(target, replace_folder=True) as tmp:
        store = EpisodeStore.create(tmp, manifest)
        index = 0
        for rd in tqdm(readers, desc="decode tubs", disable=not progress):
            for sid, recs in tub_sessions(rd).items():
                where = f"tub {rd.path}"
                images, actions = session_arrays(rd, recs, image_size)
                states = np.array([[float(r.get(k, 0.0)) for k in STATE_KEYS] for r in recs],
                                  np.float32)
                safe = np.array([record_label(r, label, csv_labels, where, rd.path.name)
                                 for r in recs], np.uint8)
                meta = dict(rd.metadata, tub=str(rd.path), session=sid)
                store.write_episode(index, Episode(images, actions, states, safe, meta))
                index += 1
        store.seal()
        (tmp / "DONE").write_text("ok\n")
