"""The bytes a small collection of each built-in system writes, so that a change to
collection can be checked to change none of them: run it at two commits and compare.

Each system collects a few training and evaluation episodes with several controllers
(and, where it has one, a randomized appearance); the script prints per system a SHA-256
over every episode's arrays and metadata and the store's manifest (less creation times
and the folders it was written to). Two commits that print the same hashes collected the
same episodes.

    python benchmarks/collection_bytes.py --root /tmp/collect-a
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

TINY = {"distill": {"iterations": 1, "episodes_per_iteration": 1, "max_steps": 30, "epochs": 1}}
CONFIGS = {
    "donkey": {"episodes": 3, "eval_episodes": 2, "max_steps": 30, "randomized": 0.5,
               "randomized_look": "own",
               "controllers": [{"kind": "distilled"}, {"kind": "distilled", "noise": 0.3},
                               {"kind": "random"}], **TINY},
    "cartpole": {"episodes": 3, "eval_episodes": 2, "max_steps": 40, "randomized": 0.5,
                 "controllers": [{"kind": "distilled"}, {"kind": "random", "epsilon": 0.2}],
                 **TINY},
    "carracing": {"episodes": 2, "eval_episodes": 1, "max_steps": 60,
                  "controllers": [{"kind": "random", "noise": 0.2}]},
}
#: what differs between two collections of the same episodes
VOLATILE = ("created_at", "sealed_at", "root", "tub", "tubs", "path")


def _plain(value):
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items() if k not in VOLATILE}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


def fingerprint(store) -> str:
    h = hashlib.sha256()
    for name in store.names():
        folder = store.episodes_dir / name
        for f in sorted(folder.glob("*.npy")):
            h.update(f.name.encode())
            h.update(f.read_bytes())
        h.update(json.dumps(_plain(json.loads((folder / "meta.json").read_text())),
                            sort_keys=True).encode())
    h.update(json.dumps(_plain(store.manifest), sort_keys=True, default=str).encode())
    return h.hexdigest()


def main() -> None:
    from safepred.cli import build
    from safepred.collection import CollectConfig, collect

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", required=True, help="an empty folder to collect into")
    args = p.parse_args()
    for system, raw in CONFIGS.items():
        cfg = build(CollectConfig, {"system": system, "root": str(Path(args.root) / system),
                                    "image_size": 32, "progress": False, **raw}, "collect")
        store = collect(cfg)
        print(f"{system:10s} {len(store.names())} episodes  {fingerprint(store)}")


if __name__ == "__main__":
    main()
