"""The valid input domain's rules on clean frames: the share of a fitted model's clean
frames that each rule puts outside, on the training episodes it was fitted on and on the
evaluation episodes (cal / val / test) it never saw, and the share of frames outside for
any reason, with the rules of issue 47 (featureless, no structure, frozen) and without.

Each rule is counted on its own (a frame can break several). Episodes are the
independent draws: their number is printed beside each share. Without ``--model_uri``
the domain is fitted here on the store's training episodes, as a fit fits it for a
predictor without photometric augmentation or appearance views (the rules of issue 47
read the frames alone; only the intensity range would differ), and judged as a monitor
that does not adapt.

    python benchmarks/domain_rules.py --model_uri models:/safepred-donkey@champion \
        --store data/donkey/store-*
    python benchmarks/domain_rules.py --store "data/cartpole/episodes_store"
"""

from __future__ import annotations

import argparse
import glob

import numpy as np
from tqdm.auto import tqdm

import safepred
from safepred.adaptation.domain import spread, still_runs
from safepred.data.store import EpisodeStore
from safepred.inputs import in_domain


def rules(domain, frames: np.ndarray, actions: np.ndarray, adapted: bool) -> dict:
    """Per frame (T,), whether each rule of the domain (``InputDomain.breaks``) and the
    frozen-camera rule of the loop puts it outside, each on its own."""
    gray = np.asarray(frames).mean(-1) / 255.0
    judged = domain.judges_blur or domain.judges_features
    broken = domain.breaks(gray.mean((1, 2)), actions, adapted,
                           domain.frame_sharpness(gray) if judged else None, spread(gray))
    out = {"action": broken["action"], "intensity": broken["dark"] | broken["bright"]}
    if "blur" in broken:
        out["blur"] = broken["blur"]
    out["featureless"], out["no structure"] = broken["featureless"], broken["structure"]
    out["frozen"] = still_runs(frames) > domain.frozen_after
    return out


def _fitted_here(store):
    """A monitor loop holding only a domain fitted on the store's training episodes (the
    fit's own ``engine.train_inputs``, over every episode that is not an evaluation one)."""
    from types import SimpleNamespace

    from safepred.calibration.postprocess import PostProcessor
    from safepred.engine import train_inputs
    from safepred.loop import MonitorLoop

    names = store.names()
    train = [i for i, n in enumerate(names) if store.load(n).meta.get("role") != "eval"]
    dm = SimpleNamespace(store=store, names=names, episode_splits={"train": np.array(train)})
    actions, intensities, sharp, spreads, still = train_inputs(dm)
    post = PostProcessor().fit_domain(actions, intensities, sharpnesses=sharp,
                                      spreads=spreads, still=still)
    shape = store.manifest["image_shape"]
    return MonitorLoop([1], 1, shape[0], store.manifest["action_dim"], post)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model_uri", default=None, help="a fitted model (default: fit the "
                   "domain on the store's training episodes)")
    p.add_argument("--store", required=True, help="the episode store the model was fitted on")
    args = p.parse_args()
    store = EpisodeStore.open(glob.glob(args.store)[0])
    if args.model_uri is not None:
        monitor = safepred.load(args.model_uri)
    else:
        monitor = _fitted_here(store)
    domain = monitor.postprocessor.domain
    if domain is None or not domain.judges_features:
        raise SystemExit("the model's domain judges no featureless frames (fitted before)")
    adapted = monitor.adapt != "off"
    counts: dict[str, dict[str, int]] = {}
    frames_in: dict[str, int] = {}
    episodes: dict[str, int] = {}
    any_now: dict[str, int] = {}
    any_before: dict[str, int] = {}
    for name in tqdm(store.names(), desc="frames"):
        ep = store.load(name)
        group = "training" if ep.meta.get("role") != "eval" else "evaluation"
        frames, actions = np.asarray(ep.images), np.asarray(ep.actions, float)
        fired = rules(domain, frames, actions, adapted)
        for rule, hit in fired.items():
            counts.setdefault(group, {}).setdefault(rule, 0)
            counts[group][rule] += int(hit.sum())
        frames_in[group] = frames_in.get(group, 0) + len(frames)
        episodes[group] = episodes.get(group, 0) + 1
        gray = frames.mean(-1) / 255.0
        why, _ = in_domain(monitor.postprocessor.domain, gray, actions.astype(np.float32),
                           adapted, still=still_runs(frames))
        any_now[group] = any_now.get(group, 0) + int((why != "").sum())
        sharp = domain.frame_sharpness(gray) if domain.judges_blur else None
        old = domain.reasons(gray.mean((1, 2)), actions, adapted, sharp)  # no spread, no run
        any_before[group] = any_before.get(group, 0) + int((old != "").sum())
    print(f"model {args.model_uri or 'none: domain fitted here'} (adapting: {adapted}); "
          f"store {store.root}")
    print("| frames | episodes | frames | " + " | ".join(counts["training"]) +
          " | outside, any rule | outside, without the new rules |")
    print("|---" * (len(counts["training"]) + 5) + "|")
    for group in ("training", "evaluation"):
        n = frames_in[group]
        cells = [f"{counts[group][r] / n:.5f} ({counts[group][r]})" for r in counts[group]]
        print(f"| {group} | {episodes[group]} | {n} | " + " | ".join(cells) +
              f" | {any_now[group] / n:.5f} ({any_now[group]}) | "
              f"{any_before[group] / n:.5f} ({any_before[group]}) |")


if __name__ == "__main__":
    main()
