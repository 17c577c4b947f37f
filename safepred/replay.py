"""Replay a registered monitor in the robot's loop: ``safepred replay``.

    python -m safepred.replay --config conf/donkey.yaml \\
        --model_uri models:/safepred-donkey@champion --episodes 20 [--shift true] \\
        [--online.enabled true]
    python -m safepred.replay --model_uri models:/safepred-donkey@champion \\
        --tub /data/tub_1 /data/tub_2 --label.key pos/cte --label.threshold 0.35

Simulator episodes (fresh ones, with a seed nothing was fitted on; ``--shift``: under the
shifted appearance) or recorded Tub v2 drives are fed to ``SafetyMonitor.step`` frame by
frame, with the true safety of each step given to it as it happens (so predictions are
resolved k steps later, and with ``--online`` the intervals adapt across the whole
deployment). Writes a CSV per drive and a figure per episode (p_safe with its interval,
the true future safety, alarms and shift scores), and logs them with the coverage of
static and online intervals, the ECE of the served chance, the alarm F1 / FPR and the
shift signal to an MLflow run of its own (experiment ``<system>-monitor``). With
``--online.recalibrate true`` the chance itself is recalibrated online from the same
delayed outcomes (``calibration.online.OnlineRecalibration``), and with ``--online.alarm
true`` the alarm thresholds are tracked so that unsafe windows pass at the rate
``--online.alarm_fpr`` (``calibration.online.OnlineAlarm``). ``--look own`` shows the
monitor each simulated Donkey drive drawn again in the system's own look from its recorded
poses: under ``--shift`` the controller still drives in the new palette, so what is left
of the loss is the drive's, not the monitor's reading of it. ``--oracle true`` puts a
reference beside the monitor's numbers: the state oracle, fitted on these very drives'
true states (cross-fitted by drive, ``oracle.drive_ceiling``), reports its AUROC and its
best F1 at the alarm's FPR.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import mlflow
import numpy as np

from safepred.adaptation.corruptions import FAMILIES, corrupt
from safepred.calibration.metrics import score_auroc
from safepred.calibration.online import OnlineConfig
from safepred.cli import accept_fit_keys, make_parser, parse
from safepred.collection import LOOKS, CollectConfig, collect, share_controller
from safepred.console import quiet
from safepred.data.tubs import TubLabelConfig, record_label, session_arrays, tub_sessions
from safepred.errors import ConfigError, DataError, run_main
from safepred.evaluation import episode_table
from safepred.registry import load
from safepred.replaying import replay
from safepred.systems import make_system, system_class
from safepred.systems.donkey.tub import TubReader, read_label_csv
from safepred.tracking import experiment_id, tracking_uri


def parser():
    """``safepred replay``'s parser."""
    p = make_parser("python -m safepred.replay", __doc__)

    p.add_argument("--model_uri", type=str, required=True,
                   help="models:/safepred-<system>@champion, runs:/<id>/model or a monitor file "
                        "(--model is the fit config's model section, read past here)")
    p.add_argument("--collect", type=CollectConfig | None, default=None,
                   help="the system's collection settings (from --config conf/<system>.yaml)")
    p.add_argument("--episodes", type=int, default=10, help="fresh simulator episodes")
    p.add_argument("--seed", type=int, default=7, help="their seed (nothing was fitted on it)")
    p.add_argument("--shift", type=bool, default=False, help="under the shifted appearance")
    p.add_argument("--look", type=str, default="camera",
                   help="what the monitor sees of a simulated drive: camera (the frames its "
                        "camera saw) or own (donkey: the drive drawn again from its recorded "
                        "poses in the system's own look; with --shift, what a monitor that "
                        "read every palette as its own would see while the controller drives "
                        "under the new one)")
    p.add_argument("--tub", type=str, nargs="+", default=None,
                   help="replay recorded Tub v2 drives instead (needs no --config): "
                        "folder(s) after one --tub, as in predict, with --label.* saying "
                        "where their true safety comes from")
    p.add_argument("--label", type=TubLabelConfig | None, default=None,
                   help="the tubs' safety label: --label.key pos/cte --label.threshold 0.35")
    p.add_argument("--online", type=OnlineConfig, default=OnlineConfig(),
                   help="adaptive conformal intervals (--online.enabled=true)")
    p.add_argument("--degrade", type=str | None, default=None,
                   help="a camera degradation of every frame the monitor sees, "
                        "<family>-<severity> (adaptation.corruptions: dark-2, noise-1, ...)")
    p.add_argument("--adapt", type=str | None, default=None,
                   help="override the model's normalisation adaptation: off, always or "
                        "shifted (see monitor.adapt)")
    p.add_argument("--adapt_momentum", type=float | None, default=None,
                   help="override the adaptation's momentum per batch of 8 frames (see "
                        "monitor.adapt_momentum)")
    p.add_argument("--adapt_reset", type=str | None, default=None,
                   help="override when the adapted statistics go back to the fitted ones: "
                        "deployment or episode (see monitor.adapt_reset)")
    p.add_argument("--memo", type=str | None, default=None,
                   help="override the model's MEMO of the head in the loop: off, always or "
                        "shifted (see monitor.memo)")
    p.add_argument("--mount", type=str | None, default=None,
                   help="override what the monitor does about a camera that moved since "
                        "training: off, detect or adapt (see monitor.mount)")
    p.add_argument("--when_shifted", type=str | None, default=None,
                   help="override the model's answer to a window the shift score flags: "
                        "keep, alarm or lower (see monitor.when_shifted)")
    p.add_argument("--oracle", type=bool, default=False,
                   help="also score the drives by the state oracle fitted on their own true "
                        "states (cross-fitted by drive; simulated drives only): a reference "
                        "for what the true state predicts of them, beside the monitor's "
                        "numbers")
    p.add_argument("--figures", type=int, default=5, help="figures of the first N episodes")
    p.add_argument("--out", type=str, default="replay", help="folder for CSVs and figures")
    p.add_argument("--log", type=bool, default=True, help="log the replay to MLflow")
    p.add_argument("--progress", type=bool, default=True)
    return accept_fit_keys(p)


def _episodes(args):
    """(name, images, actions, safe, failure, states) of every drive to replay (states:
    None for recorded tubs)."""
    # the shift's settings live with the UDA evaluation (Lightning: seconds at import)
    from safepred.uda import shifted_config

    if args.tub:
        yield from _tub_drives(args.tub, args.label, args.image_size)
        return
    if args.collect is None:
        raise ConfigError("pass --config conf/<system>.yaml (the collection settings) or --tub")

    base = args.collect
    cfg = base.plain(root=f"{base.root}-replay-seed{args.seed}", seed=args.seed,
                     episodes=args.episodes, progress=args.progress)
    if args.shift:
        cfg = dataclasses.replace(shifted_config(cfg, args.episodes),
                                  root=f"{base.root}-replay-seed{args.seed}-shifted")
    share_controller(base, cfg)
    store = collect(cfg)
    redraw = _own_look(base, store) if args.look == "own" else None
    for name in store.names():
        ep = store.load(name)
        images = np.asarray(ep.images)
        if redraw is not None:
            images = redraw(images, np.asarray(ep.states))
        yield (name, images, np.asarray(ep.actions), np.asarray(ep.safe),
               ep.meta.get("end") == "failure", np.asarray(ep.states, np.float32))


def _own_look(base, store):
    """(frames, states) -> the drive's frames drawn again in the system's own look."""
    system = make_system(base.system, base.image_size, **base.system_kwargs)
    names = list(store.manifest.get("state_names", []))
    own = int(system.appearance_seed)
    return lambda frames, states: system.appearance_views(frames, states, names, own,
                                                          np.arange(len(frames)))


def _check_look(args) -> None:
    """``--look`` before any work: camera, or own for simulated donkey drives."""
    if args.look not in LOOKS:
        raise ConfigError(f"--look is {' or '.join(LOOKS)}, got {args.look!r}")

    if args.look == "own" and (args.tub or args.collect is None
                               or not system_class(args.collect.system).redraws):
        raise ConfigError("--look own draws simulated drives again from their recorded poses: "
                          "it needs the config of a system that can (conf/donkey.yaml; no "
                          "--tub)")
    if args.shift and args.collect is not None and not args.tub and \
            not system_class(args.collect.system).randomizes:
        raise ConfigError(f"--shift drives under a randomized appearance, which "
                          f"{args.collect.system} does not have (randomize_appearance)")


def _degradation(degrade: str | None) -> tuple[str, int] | None:
    """(family, severity) of ``--degrade`` (checked before any work)."""
    if degrade is None:
        return None

    family, _, severity = degrade.rpartition("-")
    if family not in FAMILIES or severity not in ("1", "2", "3"):
        raise ConfigError(f"--degrade must be <family>-<1|2|3> with a family of "
                          f"{list(FAMILIES)}, got {degrade!r}")
    return family, int(severity)


def _degraded(drives, degrade: tuple[str, int] | None, seed: int, aspect: float = 1.0):
    """``drives`` with every frame under the camera degradation ``degrade`` (a roll
    through the camera's squeeze ``aspect``)."""
    if degrade is None:
        yield from drives
        return

    for e, (name, images, *rest) in enumerate(drives):
        yield (name, corrupt(images, *degrade, seed * 100003 + e, aspect=aspect), *rest)


def _tub_drives(tubs: list[str], label, image_size: int):
    """Recorded sessions as drives, their safety from the label source (as in predict)."""
    if label is None:
        raise ConfigError("replaying tubs needs the true safety of each step: --label.key "
                          "pos/cte --label.threshold 0.35, or --label.csv FILE")
    csv_labels = read_label_csv(label.csv) if label.csv else None
    for path in tubs:
        if not Path(path).is_dir():
            raise DataError(f"tub folder {path} does not exist; pass a Tub v2 folder to --tub")
        reader = TubReader(path)
        failure = reader.metadata.get("end") == "failure"
        for sid, recs in tub_sessions(reader).items():
            images, actions = session_arrays(reader, recs, image_size)
            safe = np.array([record_label(r, label, csv_labels, f"tub {path}",
                                          reader.path.name) for r in recs], np.uint8)
            yield f"{Path(path).name}-{sid or 'session'}", images, actions, safe, failure, None


def _main(argv: list[str] | None) -> None:
    args = parse(parser(), argv)
    degrade = _degradation(args.degrade)
    _check_look(args)
    if args.oracle and args.tub:
        raise ConfigError("--oracle reads the simulator's true states, which recorded tubs do "
                          "not have: drop --oracle, or replay simulated drives (--config "
                          "conf/<system>.yaml)")
    if args.oracle and args.episodes < 2:
        raise ConfigError(f"--oracle is cross-fitted by drive and needs at least two drives, "
                          f"got --episodes {args.episodes}; pass --episodes 2 or more")
    monitor = load(args.model_uri)
    monitor.configure(args.when_shifted, args.adapt_reset, args.adapt, args.adapt_momentum,
                      args.memo, args.mount)
    args.image_size = monitor.image_size
    system = monitor.info.get("system", "custom")
    out = Path(args.out)
    fps = None if args.tub or args.collect is None else args.collect.frame_rate()
    aspect = monitor.postprocessor.camera_aspect
    metrics = replay(monitor, _degraded(_episodes(args), degrade, args.seed, aspect), out,
                     args.online, args.figures, args.progress, args.oracle, fps)
    if args.shift and monitor.shift is not None and args.collect is not None \
            and args.look == "camera":
        metrics.update(_shift_auroc(monitor, args))
    if args.log:
        _log(system, args, out, metrics)
    table = episode_table(metrics, list(monitor.horizons))
    if table:
        print(table + "\n")
    print(json.dumps(metrics, indent=2))


def _shift_auroc(monitor, args) -> dict[str, float]:
    """AUROC of the per-frame shift score, shifted frames against normal ones (fresh
    episodes of the same seed without the shift), scored by the fitted detector: the
    deployment's adapted statistics are reset first (they would move the normal frames'
    scores too)."""
    monitor.reset()
    normal_args = args.clone()
    normal_args.shift = False
    scores = {True: [], False: []}
    for flag, source in ((False, _episodes(normal_args)), (True, _episodes(args))):
        for _, images, actions, *_ in source:
            res = monitor.predict_episode(images, actions)
            if "shift_score" in res:
                scores[flag].append(res["shift_score"])
    if not scores[True] or not scores[False]:
        return {}
    a, b = np.concatenate(scores[False]), np.concatenate(scores[True])
    auroc = score_auroc(np.concatenate([a, b]),
                        np.concatenate([np.zeros(len(a), bool), np.ones(len(b), bool)]))
    return {"shift_auroc": auroc,
            "shift_false_alarm_normal": float((a > monitor.shift.threshold).mean()),
            "shift_detected_shifted": float((b > monitor.shift.threshold).mean())}


def _log(system: str, args, out: Path, metrics: dict[str, float]) -> None:
    mlflow.set_tracking_uri(tracking_uri())
    # the experiment by id, not set_experiment: no process-wide active experiment is left
    # behind for a later fit's run in another one
    tags = {"model_uri": args.model_uri, "shift": str(args.shift),
            "when_shifted": str(args.when_shifted or "model"),
            "adapt": str(args.adapt or "model"),
            "adapt_momentum": str(args.adapt_momentum or "model"),
            "memo": str(args.memo or "model"), "mount": str(args.mount or "model"),
            "degrade": str(args.degrade or "none"),
            "look": args.look, "online": str(args.online.enabled), "seed": str(args.seed)}
    with mlflow.start_run(experiment_id=experiment_id(f"{system}-monitor"), tags=tags):
        mlflow.log_metrics({k: v for k, v in metrics.items() if np.isfinite(v)})
        mlflow.log_params({"episodes": args.episodes, "gamma": args.online.gamma,
                           "recent": args.online.recent,
                           "recalibrate": args.online.recalibrate,
                           "alarm": args.online.alarm, "alarm_fpr": args.online.alarm_fpr,
                           "alarm_gamma": args.online.alarm_gamma})
        mlflow.log_artifacts(str(out), "replay")


def main(argv: list[str] | None = None) -> int:
    quiet()
    return run_main(_main, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    raise SystemExit(main())
