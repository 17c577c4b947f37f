"""A camera that moved on the car: a registered monitor on fresh drives seen through a
shifted, rolled, pitched or zoomed view, with its mount check off, detecting or adapting.

Collects ``--episodes`` fresh drives of the config's system (a seed of its own, nothing was
fitted or chosen on them; the same store as ``shift.py`` with that seed), then scores them
as one deployment, in order (what the monitor learns of its mount carries from one drive
to the next, as ``step`` over them would), under each condition: ``clean`` and
``<family>-<severity>`` of the geometric families (``corruptions.GEOMETRIC``: shift and
roll may guide a choice, pitch and zoom are held out), once per ``monitor.mount`` mode.
With ``--draw`` (Donkey) the simulator draws each drive again from its recorded poses
through a camera that moved on the car (``systems.donkey.sim.moved_camera``: turned,
rolled, pitched, a narrower lens), so the view's border shows what that camera sees rather
than a repeated border, which an encoder trained on warped views could read as the move;
``clean`` is then the drive drawn again through the camera as it was.

Per condition, mode and horizon: AUROC and ECE of P(safe) over every window, the ECE over
the windows the monitor vouches for (not flagged), the served alarm's F1 and FPR (safe =
no alarm), the share of windows flagged (an alarm forced by the domain or the mount, with
its reason) and of windows whose mount check saw a move, the good drives alarmed and the
nuisance alarms per 1,000 steps (``evaluation.episode_metrics``), and the move the check
had found by the deployment's end.

    python benchmarks/mount.py --config conf/donkey.yaml \\
        --model models:/safepred-donkey@champion --episodes 40 --seed 9

``--refit`` fits the model's mount check again as registration now fits it
(``engine.fit_camera_mount``) on the train and cal drives of the config's own store, so
that a model registered before a change of the check is measured under the new one.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

import safepred
from safepred.adaptation.corruptions import GEOMETRIC, GEOMETRIC_HELD_OUT, SEVERITIES, corrupt
from safepred.calibration.alarm import MOUNT
from safepred.calibration.metrics import auroc, ece, f1_score, false_positive_rate
from safepred.collect import config_from_args
from safepred.collection import collect, share_controller
from safepred.evaluation import episode_metrics, pool_drives, score_store, store_truths


def drawn(base, store, states: list[np.ndarray], condition: str):
    """``images(frames, e)`` that draws episode e again from its recorded poses
    (``states[e]``) through the camera of ``condition`` (``clean``: the camera as it
    was), by the simulator."""
    from safepred.systems import make_system
    from safepred.systems.donkey.sim import moved_camera

    kwargs = dict(base.system_kwargs)
    if condition != "clean":
        family, severity = condition.rsplit("-", 1)
        kwargs.update(moved_camera(family, SEVERITIES[family][int(severity) - 1],
                                   kwargs.get("camera_hfov_deg", 100.0),
                                   kwargs.get("camera_pitch_deg", 18.0)))
    system = make_system(base.system, base.image_size, **kwargs)
    if not hasattr(system, "appearance_views"):
        raise SystemExit(f"--draw needs a system that draws recorded drives again "
                         f"(Donkey), not {base.system}")
    names, look = list(store.manifest.get("state_names", [])), int(system.appearance_seed)

    def images(frames, e):
        return system.appearance_views(frames, states[e], names, look, np.arange(len(frames)))
    return images


def refit_mount(monitor, config: str, base) -> None:
    """Fit ``monitor``'s mount check again as registration now fits it
    (``engine.fit_camera_mount``), on the train and cal drives of the config's store,
    split as the fit resolves its ``data`` section; the rest of the model is left as it
    was."""
    import yaml

    from safepred.data.datamodule import SequenceDataModule
    from safepred.engine import fit_camera_mount
    from safepred.settings import parser

    fit = parser()
    data = yaml.safe_load(fit.dump(fit.parse_args(["--config", config])))["data"]
    dm = SequenceDataModule(**{**data, "root": str(collect(base).root)})
    dm.setup()
    fit_camera_mount(monitor.postprocessor, dm)
    m = monitor.postprocessor.mount
    print(f"mount check refitted: lag {m.lag}, sideways thresholds "
          f"{', '.join(f'{t:.2f}' for t in m.thresholds[:, 0])} px")


def rows_for(monitor, store, truths, condition: str, mode: str, seed: int, fps,
             images=None) -> list[dict]:
    """One condition under one mount mode: a row per horizon (module doc); ``images``:
    the drives' frames as that condition shows them (default: ``corrupt``'s warp)."""
    if images is None and condition != "clean":
        family, severity = condition.rsplit("-", 1)
        aspect = monitor.postprocessor.camera_aspect  # a roll is the camera's
        images = lambda frames, e: corrupt(frames, family, int(severity),  # noqa: E731
                                           seed=seed * 100003 + e, aspect=aspect)
    monitor.configure(mount=mode)
    monitor.reset()
    s = score_store(monitor, store, images, deployment=True)
    n = len(s["episode"])
    flagged = np.asarray(s.get("out_of_domain", np.zeros(n, bool)), bool)
    moved = np.asarray(s.get("mount_moved", np.zeros(n, bool)), bool)
    drives = pool_drives(s, s["alarm"], truths)
    per = episode_metrics(drives, list(monitor.horizons), fps)
    move = s["mount"][-1] if "mount" in s else np.zeros(3)
    out = []
    for j, k in enumerate(monitor.horizons):
        ok = s["known"][:, j]
        p, y, alarm = s["p_safe"][ok, j], s["y"][ok, j], s["alarm"][ok, j]
        vouched = ok & ~flagged
        out.append({
            "condition": condition, "mode": mode, "k": int(k), "windows": int(ok.sum()),
            "episodes": len(drives), "auroc": auroc(p, y), "ece": ece(p, y),
            "ece_vouched": ece(s["p_safe"][vouched, j], s["y"][vouched, j])
            if vouched.sum() > 20 else float("nan"),
            "alarm_f1": f1_score(y, ~alarm), "alarm_fpr": false_positive_rate(y, ~alarm),
            "flagged": float(flagged[ok].mean()), "moved": float(moved[ok].mean()),
            "good_alarmed": per.get(f"episodes/interrupted_k{k}", float("nan")),
            "good_runs": per.get(f"episodes/good_runs_k{k}", float("nan")),
            "nuisance_per_1000": per.get(f"episodes/nuisance_per_1000_k{k}", float("nan")),
            "move": [float(v) for v in move]})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--model", required=True)
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--seed", type=int, default=9)
    ap.add_argument("--families", nargs="+", default=list(GEOMETRIC), choices=GEOMETRIC)
    ap.add_argument("--severities", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--modes", nargs="+", default=list(MOUNT), choices=MOUNT)
    ap.add_argument("--draw", action="store_true",
                    help="draw the moved camera with the simulator (Donkey), not a warp")
    ap.add_argument("--refit", action="store_true",
                    help="fit the model's mount check again as registration now fits it, "
                         "on the train and cal drives of the config's own store")
    ap.add_argument("--out", default="mount_benchmark.json")
    args = ap.parse_args()
    base = config_from_args(["--config", args.config])
    fresh = base.plain(root=f"{base.root}-shift-seed{args.seed}", seed=args.seed,
                       episodes=args.episodes, max_steps=base.eval_steps)
    share_controller(base, fresh)
    store = collect(fresh)
    monitor = safepred.load(args.model)
    if args.refit:
        refit_mount(monitor, args.config, base)
    if monitor.postprocessor.mount is None:
        raise SystemExit(f"{args.model} has no fitted mount check: refit it with "
                         f"monitor.mount detect or adapt")
    truths = store_truths(store)
    conditions = ["clean"] + [f"{f}-{s}" for f in args.families for s in args.severities]
    rows = []
    # the recorded poses the simulator draws each condition's camera from, read once
    states = [np.asarray(store.load(n).states) for n in store.names()] if args.draw else []
    for cond in tqdm(conditions, desc="mount", unit="condition"):
        images = drawn(base, store, states, cond) if args.draw else None
        for mode in args.modes:
            rows += rows_for(monitor, store, truths, cond, mode, args.seed, base.frame_rate(),
                             images)
    Path(args.out).write_text(json.dumps({"model": args.model, "seed": args.seed,
                                          "episodes": len(store), "drawn": args.draw,
                                          "rows": rows}, indent=1))
    how = "drawn by the simulator" if args.draw else "warped"
    print(f"{len(store)} fresh drives (seed {args.seed}) scored as one deployment, moved "
          f"views {how}; model {args.model}; saved mode "
          f"{monitor.postprocessor.alarm.config.mount}")
    print("\n| condition | mount | k | AUROC | ECE (vouched) | alarm F1 / FPR | flagged | "
          "moved seen | good drives alarmed | nuisance / 1000 | move found (dx, dy, roll) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        held = " (held out)" if r["condition"].rsplit("-", 1)[0] in GEOMETRIC_HELD_OUT else ""
        dx, dy, roll = r["move"]
        print(f"| {r['condition']}{held} | {r['mode']} | {r['k']} | {r['auroc']:.3f} | "
              f"{r['ece']:.3f} ({r['ece_vouched']:.3f}) | {r['alarm_f1']:.3f} / "
              f"{r['alarm_fpr']:.3f} | {r['flagged']:.2f} | {r['moved']:.2f} | "
              f"{r['good_alarmed']:.2f} of {r['good_runs']:.0f} | "
              f"{r['nuisance_per_1000']:.0f} | {dx:+.1f}, {dy:+.1f}, {roll:+.1f} |")
    print(f"\nrows: {args.out}")


if __name__ == "__main__":
    main()
