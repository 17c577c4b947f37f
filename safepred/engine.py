"""The engine: one fit of a pipeline, from its trained stages to its registered model.

``fit`` runs the whole fit of a config (what ``python -m safepred.fit`` and the sweep's
children call): it builds the task and data (``settings.make_cli``), opens the MLflow run
and closes it once with the outcome. ``fit_pipeline`` does the work in between: it trains
every stage the family declares (``staging``), hands the post-processor its inputs (it
fits itself, step by step, when testing starts: ``PostProcessCallback``), tests on test,
scores the state oracle, runs the shift evaluation where asked, and registers the
pipeline with the blur its monitor tolerates (``admit_blur``, on cal).
"""

from __future__ import annotations

import copy
import json
import random
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities import rank_zero_warn

from safepred.adaptation.corruptions import corrupt
from safepred.adaptation.domain import sharpness, spread, still_runs
from safepred.adaptation.mount import joined
from safepred.calibration.metrics import auroc, ece, false_positive_rate
from safepred.calibration.postprocess import PostProcessor
from safepred.callbacks import PostProcessCallback, log_metrics
from safepred.collection import CollectConfig, collect, share_controller
from safepred.data.datamodule import SequenceDataModule, uint8_to_chw
from safepred.data.latents import load_latents
from safepred.data.store import EpisodeStore
from safepred.errors import ConfigError, DataError, disk_full
from safepred.evaluation import score_store
from safepred.keys import digest
from safepred.models.encoders import (
    EXPOSURE_FREE,
    augmented_intensities,
    batch_statistics,
    photometric_range,
)
from safepred.monitor import SafetyMonitor
from safepred.oracle import oracle_metrics
from safepred.registry import log_monitor
from safepred.settings import make_cli
from safepred.staging import appearance_views, fit_stage, train_stages
from safepred.systems import make_system, system_class
from safepred.systems.base import System
from safepred.tasks.base import SafetyTask
from safepred.tracking import close_run, fit_logger, tracking_uri
from safepred.uda import UDAConfig, shift_evaluation, shifted_config


@dataclass
class FitSettings:
    """What a fit's pipeline reads from its command: the built ``sections`` (collect,
    calibration, conformal, monitor, uda, early_stopping), the parsed ``config`` (seed,
    trainer, stage epochs, registration) and ``trainer``, which builds a Lightning trainer
    from it (``LightningCLI.instantiate_trainer``)."""

    sections: dict[str, Any]
    config: Any
    trainer: Callable[..., Any]


def run_tags(task: SafetyTask, dm: SequenceDataModule, system: str, seed: Any,
             extra: dict[str, str] | None = None) -> dict[str, str]:
    """The run's tags: the system, the data's labels and what the predictor is made of
    (and ``extra``, a sweep's parent run and variant)."""
    parts = {s.module: type(s.trained(task.predictor)).__name__ for s in task.stages
             if s.module}
    args = getattr(task.predictor, "_init_arguments", {})
    return {"system": system, "pipeline": "composite" if "forecaster" in parts else "monolithic",
            "model": type(task.predictor).__name__,
            "horizons": ",".join(map(str, dm.horizons)), "label": dm.label,
            "episode_ends": "failure absorbing, time limit / end of recording masked",
            "balance": {"weights": "class weights per horizon",
                        "resample": "balanced resampling (raked over horizons)"}.get(
                dm.balance, "none"),
            "seed": str(seed),
            # what the selection split is made of: models with equal keys are comparable
            "data_key": digest({"data": dm.cache_key(), "split": "cal"}),
            **(extra or {}),
            "encoder": parts.get("encoder", "none"),
            "forecaster": str(args.get("forecaster", "none")),
            "evaluator": parts.get("evaluator", f"{args.get('kind', 'cnn')} (monolithic)")}


def report_units(dm: SequenceDataModule) -> None:
    """Print the independent units per split, warning when cal or val holds fewer than 8
    (their calibrator choice and bounds rest on few independent episodes)."""
    few = {s: dm.units_in(s) for s in ("cal", "val") if dm.units_in(s) < 8}
    if few:
        rank_zero_warn(f"only {few} episodes (or blocks) in the cal/val splits: calibrator "
                       "choice and conformal bounds rest on few independent episodes; collect "
                       "more (collect.eval_episodes)")
    print("[safepred] units per split: " + ", ".join(
        f"{s} {dm.units_in(s)}" for s in ("train", "stop", "cal", "val", "test")))


def fit_pipeline(task: SafetyTask, dm: SequenceDataModule, system: str, logger,
                 run: FitSettings) -> dict[str, Any]:
    """Train every stage, calibrate, bound, test, register: the fit inside its run."""
    sections = run.sections
    key = {"data": dm.cache_key(),
           "trainer": {k: v for k, v in dict(run.config["trainer"]).items()
                       if k in ("max_epochs", "max_steps", "limit_train_batches",
                                "fast_dev_run")},
           "seed": run.config.get("seed_everything")}
    stage_dir = Path(dm.root).parent / "stages" if sections["collect"] else \
        Path(dm.root) / "stages"

    def make_trainer(callbacks, max_epochs):
        extra = {} if max_epochs is None else {"max_epochs": max_epochs}
        return run.trainer(logger=logger, callbacks=callbacks, **extra)

    train_camera(task.predictor.encoder, dm.store.manifest)
    render, render_key = _renderer(task, sections["collect"])
    latent_dir = train_stages(task, dm, make_trainer, stage_dir, key,
                              run.config.get("stage_max_epochs"), sections["early_stopping"],
                              render, render_key)
    # the pipeline's post-processor, fitted when testing starts; cal, val and test are
    # scored over the cached latents (each frame encoded once)
    task.postprocessor = PostProcessor(sections["calibration"], sections["conformal"],
                                       sections["monitor"], task.threshold)
    encoder = task.predictor.encoder
    # an encoder of the frames' structures or stretched levels reads no exposure at all:
    # only frames with almost no light or almost all of it carry nothing it can read
    free = getattr(encoder, "frames", "rgb") in EXPOSURE_FREE
    views = appearance_views(task, dm, stage_dir, key, render, render_key) \
        if task.predictor.views > 0 else None
    actions, intensities, sharp, spreads, still = train_inputs(dm, encoder, views)
    domain = {"actions": actions, "intensities": intensities, "exposure_free": free,
              "sharpnesses": sharp, "spreads": spreads, "still": still}
    fps = _frame_rate(sections["collect"])
    callbacks = [PostProcessCallback(dm.cal_dataloader(), dm.bounds_dataloader(),
                                     _cal_latents(dm, latent_dir), drive_truths(dm), fps,
                                     domain)]
    dm.use_latents(latent_dir, task.out_steps)
    tester = run.trainer(logger=logger, callbacks=callbacks)
    tester.test(task, dataloaders=dm.test_dataloader(), verbose=False)
    dm.use_latents(None)
    summary = dm.summary()
    results: dict[str, Any] = dict(summary)
    results.update({k: float(v) for k, v in tester.callback_metrics.items()})
    results["calibrators"] = [c.name for c in task.postprocessor.calibration.calibrators]
    # privileged: the true states score the same test windows (nothing is registered).
    # Every rank computes it (the metric wrappers sync across DDP ranks); rank 0 logs it.
    oracle = oracle_metrics(dm, int(run.config.get("seed_everything") or 0), task.threshold)
    results.update(oracle)
    if tester.is_global_zero:
        log_metrics(tester, oracle)
    uda = sections["uda"]
    if uda.enabled and tester.is_global_zero:

        out = shift_evaluation(task, dm, latent_dir, _shifted_store(sections["collect"], uda),
                               uda, lambda lat, loaders, ckpt: _fit_unlogged(run, lat, loaders,
                                                                             ckpt))
        log_metrics(tester, out)
        results.update(out)
    if tester.is_global_zero:
        if isinstance(logger, MLFlowLogger):
            logger.experiment.set_tag(logger.run_id, "uda", "memo" if uda.enabled else "none")
        log_metrics(tester, summary)
        if run.config.get("register") and isinstance(logger, MLFlowLogger):
            results["model_uri"] = register(task, dm, system, logger, run.config)
        print(json.dumps(results, indent=2))
    return results


def drive_truths(dm: SequenceDataModule) -> dict[int, tuple[np.ndarray, bool]]:
    """Each episode's unsafe steps and whether a failure ended it, by its index (what the
    test split's drives are judged against)."""
    return {i: (~np.asarray(safe, bool), end == "failure")
            for i, (safe, end) in enumerate(zip(dm.safe, dm.ends, strict=True))}


def _frame_rate(collect_cfg: CollectConfig | None) -> float | None:
    """The collecting system's steps per second (None for recorded drives: not known),
    read from a system built for it, with every random generator as it was before (so the
    fit's numbers do not depend on whether it was read)."""
    if collect_cfg is None:
        return None
    state, py_state = np.random.get_state(), random.getstate()
    with torch.random.fork_rng():
        try:
            return collect_cfg.frame_rate()
        finally:
            np.random.set_state(state)
            random.setstate(py_state)


def _shifted_store(cfg: CollectConfig | None, uda: UDAConfig) -> EpisodeStore | None:
    """Fresh episodes under a shifted appearance, driven by the controller whose safety is
    predicted (its distilled policy is copied, not distilled anew under the shift)."""
    shifted = shifted_config(cfg, uda.ood_episodes) if cfg is not None else None
    if shifted is None:
        return None
    share_controller(cfg, shifted)
    return collect(shifted)


def _fit_unlogged(run: FitSettings, task: SafetyTask, loaders, ckpt: Path) -> None:
    """Train a helper model's stage without logging (its hyperparameters would clash)."""
    fit_stage(task, lambda cbs, n: run.trainer(logger=False, callbacks=cbs),
              loaders, ckpt, None, run.sections["early_stopping"])


def _renderer(task: SafetyTask, collect_cfg):
    """What draws the training frames under other appearances for the invariance stage
    (``data.views``), and what decides its drawings: the collecting system's own
    ``appearance_views``. None where no stage needs it, or the frames were not simulated."""
    if task.predictor.views <= 0 or collect_cfg is None or collect_cfg.tubs:
        return None, None

    system = make_system(collect_cfg.system, collect_cfg.image_size,
                         **collect_cfg.system_kwargs)
    if type(system).appearance_views is System.appearance_views:
        return None, None
    return system.appearance_views, {"system": collect_cfg.system,
                                     "kwargs": collect_cfg.system_kwargs,
                                     "image_size": collect_cfg.image_size}


def train_inputs(dm: SequenceDataModule, encoder=None, views: Path | None = None):
    """The training episodes' actions (n, A), per-frame mean intensities (n,), with those
    ``encoder``'s photometric augmentation reached and those of the appearance ``views``
    its invariance stage trained on, the same frames' ``sharpness`` and ``spread``, and the
    longest run of identical frames in an episode: what the model's valid input domain is
    fitted on."""
    actions, intensities, sharp, sample, spreads, still = [], [], [], [], [], 0
    for n, i in enumerate(dm.episode_splits["train"]):
        ep = dm.store.load(dm.names[int(i)])
        actions.append(np.asarray(ep.actions, float))
        gray = np.asarray(ep.images).mean(-1)
        intensities.append(gray.mean((1, 2)) / 255.0)
        sharp.append(sharpness(gray))
        spreads.append(spread(gray) / [255.0, 1.0])
        still = max(still, int(still_runs(np.asarray(ep.images)).max(initial=0)))
        if n < 10:  # frames for the colour augmentation's sampled intensities
            sample.append(np.asarray(ep.images[::10]))
    m = np.concatenate(intensities)
    if views is not None:
        for p in sorted(views.glob("*[0-9].npy")):
            v = np.load(p, mmap_mode="r")
            gray = np.asarray(v).mean(-1).reshape(-1, *v.shape[2:4])  # (T, views, S, S, 3)
            m = np.append(m, gray.mean((1, 2)) / 255.0)
            sharp.append(sharpness(gray))
            spreads.append(spread(gray) / [255.0, 1.0])
    augment = getattr(encoder, "augment", 0.0) if encoder is not None else 0.0
    # an encoder trained on perturbed frames has seen the intensities they span
    m = np.append(m, photometric_range((m.min(), m.max()), augment))
    if getattr(encoder, "colour", 0.0) > 0:  # and those its colour maps give (sampled)


        frames = np.concatenate(sample)[:400]
        x = torch.from_numpy(np.ascontiguousarray(frames)).float().div(255).permute(0, 3, 1, 2)
        with torch.random.fork_rng():
            torch.manual_seed(0)
            m = np.append(m, augmented_intensities(encoder, x, draws=20).numpy())
    return np.concatenate(actions), m, np.concatenate(sharp), np.concatenate(spreads), still


def mount_inputs(dm: SequenceDataModule, episodes: int = 100, lag: int = 0
                 ) -> dict[str, Any]:
    """What the camera mount's check is fitted on (``PostProcessor.fit_mount``): the
    training frames' mean grey frame (the view the model learnt; with a ``lag``, of the
    frames that ``lag`` more frames of their drive follow, ``mount.joined``), and the grey
    frames of the first ``episodes`` cal drives (how far a clean deployment's estimate
    strays)."""
    train = (np.asarray(dm.store.load(dm.names[int(i)]).images, np.float64).mean(-1) / 255.0
             for i in dm.episode_splits["train"])
    clean = [(np.asarray(dm.store.load(dm.names[int(i)]).images, np.float32).mean(-1) / 255.0)
             for i in dm.episode_splits["cal"][:episodes]]
    return {"reference": joined(train, lag), "clean": clean}


def train_camera(encoder, manifest: dict[str, Any]) -> None:
    """Give an encoder that trains for a moved mount (``geometric`` > 0) the camera's
    aspect of the system that collected the store (``camera_geometry``), so that its
    training rolls the frames as that camera rolls; any other encoder is left as it is."""
    if getattr(encoder, "geometric", 0.0) > 0:
        encoder.camera_aspect = camera_geometry(manifest)[1]


def camera_geometry(manifest: dict[str, Any]) -> tuple[bool, float]:
    """How the camera of the system that collected a store (its ``manifest``) sees: whether
    it looks ahead over the ground (``System.ground_camera``; its
    ``system_kwargs.ground_camera`` where given, a gymnasium env) and its picture's squeeze
    into the frame (``System.camera_aspect``, read from the system built as the store's
    config says, after its first frame). A system no class answers to: (False, 1.0)."""
    config = manifest.get("config") or {}
    kwargs = dict(config.get("system_kwargs") or {})
    given = kwargs.get("ground_camera")
    try:
        cls = system_class(str(manifest.get("system", "")))
    except ConfigError:
        return bool(given), 1.0
    ground = bool(cls.ground_camera if given is None else given)
    size = int((manifest.get("image_shape") or [64])[0])
    try:
        system = make_system(str(manifest["system"]), size, **kwargs)
    except (ConfigError, TypeError, ValueError):
        return ground, float(cls.camera_aspect)
    try:
        system.reset(seed=0)
    except Exception as exc:  # noqa: BLE001 - the check is fitted anyway, square
        warnings.warn(f"the camera's aspect could not be read from a first frame of "
                      f"{manifest['system']} ({exc}); the mount check takes "
                      f"{system.camera_aspect}", stacklevel=2)
    finally:
        system.close()
    return ground, float(system.camera_aspect)


def fit_camera_mount(postprocessor: PostProcessor, dm: SequenceDataModule) -> None:
    """Fit the camera mount's check as registration does: on the train and cal drives
    (``mount_inputs``), with the system's camera geometry (``camera_geometry``) and a lag
    of the longest horizon (a drive's last frames before its end never join the mean).
    Training drives all shorter than the lag leave no check (a warning says so)."""
    ground, aspect = camera_geometry(dm.store.manifest)
    lag = max(dm.horizons)
    try:
        inputs = mount_inputs(dm, lag=lag)
    except ValueError as exc:
        warnings.warn(f"no camera-mount check: {exc}", stacklevel=2)
        return
    postprocessor.fit_mount(**inputs, ground=ground, aspect=aspect, lag=lag)


def _cal_latents(dm: SequenceDataModule, latent_dir: Path | None):
    """The cal episodes' frame latents, what the shift score is fitted on (None without an
    encoder)."""
    if latent_dir is None:
        return None


    names = [dm.names[i] for i in dm.episode_splits["cal"]]
    return np.concatenate([load_latents(latent_dir, n)[0] for n in names])


def register(task: SafetyTask, dm: SequenceDataModule, system: str, logger, config) -> str:
    """Package the predictor and its fitted post-processor as one pyfunc model and
    register it. The post-processor's last steps are fitted here: the camera mount's
    check (on train and cal frames) and the blur its domain admits (``admit_blur``)."""
    if task.postprocessor.alarm.config.mount != "off":
        fit_camera_mount(task.postprocessor, dm)
    monitor = SafetyMonitor(task.predictor, dm.horizons, dm.window, dm.image_size,
                            dm.action_dim, task.postprocessor,
                            {"system": system, "label": dm.label,
                             "model": type(task.predictor).__name__})
    admit_blur(monitor, dm)
    ep = dm.store.load(dm.names[int(dm.episode_splits["test"][0])])
    example = {"images": np.ascontiguousarray(ep.images[: dm.window])[None],
               "actions": np.ascontiguousarray(ep.actions[: dm.window])[None]}
    return log_monitor(monitor, logger.run_id, system, config["alias"], example,
                       config["champion"], config.get("max_fpr"))


def admit_blur(monitor, dm: SequenceDataModule, episodes: int = 100) -> None:
    """Fit the post-processor's last step (``PostProcessor.fit_blur``) for ``monitor``:
    its pipeline scores the first ``episodes`` cal episodes, sharp and blurred
    (``corruptions``), and, where the monitor adapts its normalisation in the loop
    (``monitor.adapt``), again with its encoder's batch-norm statistics re-estimated on
    the blurred frames (what adapting to a blurred stream settles on). Cal is what the
    post-processor is fitted on, and nothing reported is measured on it."""
    names = [dm.names[int(i)] for i in dm.episode_splits["cal"][:episodes]]
    encoder = getattr(monitor, "encoder", None)

    @torch.no_grad()
    def adapt_to(severity: int) -> None:  # the statistics of the blurred cal frames
        for m in encoder.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.reset_running_stats()
        with batch_statistics(encoder, momentum=None):
            for n in names:
                frames = corrupt(np.asarray(dm.store.load(n).images), "blur", severity)
                for i in range(0, len(frames) - 1, 64):
                    encoder.encode(uint8_to_chw(frames[i:i + 64]))

    def score(severity: int, adapted: bool) -> tuple[list[dict[str, float]], np.ndarray]:
        sharp: list[np.ndarray] = []

        def images(frames: np.ndarray, e: int) -> np.ndarray:
            out = corrupt(frames, "blur", severity)
            sharp.append(sharpness(out.mean(-1)))
            return out

        fitted = copy.deepcopy(encoder.state_dict()) if adapted else None
        try:
            if adapted:
                adapt_to(severity)
            s = score_store(monitor, dm.store, images if severity else None, names=names)
        finally:
            if fitted is not None:
                encoder.load_state_dict(fitted)
        rows = []
        for j in range(len(monitor.horizons)):
            ok = s["known"][:, j]
            p, y = s["p_safe"][ok, j], s["y"][ok, j]
            rows.append({"auroc": auroc(p, y), "ece": ece(p, y),
                         "fpr": false_positive_rate(y, ~s["alarm"][ok, j])})
        return rows, np.concatenate(sharp) if sharp else np.zeros((0, 2))

    # each score reads the frames with the statistics it says: the monitor's own stream
    # adaptation stays off meanwhile (adapt_to is what adapting to a blurred stream gives),
    # and so does the mount check (a cal drive's camera did not move)
    adapts = getattr(monitor, "norm", None) is not None
    mode, mount = monitor.adapt, monitor.mount_mode
    monitor.set_adaptation("off")
    monitor.configure(mount="off")
    try:
        monitor.postprocessor.fit_blur(score, adapts=adapts)
    finally:
        monitor.set_adaptation(mode, monitor.postprocessor.alarm.config.adapt_momentum)
        monitor.configure(mount=mount)


def interrupted(exc: BaseException) -> bool:
    """Whether ``exc`` was caused by Ctrl-C or SIGTERM: a library that catches the
    interrupt mid-write (MLflow's store does) raises its own error from it."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, (KeyboardInterrupt, SystemExit)):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def fit(argv: list[str] | Any | None = None) -> dict[str, float]:
    """Run the whole fit in its MLflow run, closed once with its outcome (a disk found full
    named as such); returns the test metrics. ``argv``: command-line arguments, or
    a config object (a dict, or the Namespace a fit parser gives, as the sweep passes)."""
    cli = make_cli(argv)
    task: SafetyTask = cli.model
    dm: SequenceDataModule = cli.datamodule
    dm.setup()
    report_units(dm)
    system = dm.store.manifest.get("name") or dm.store.manifest.get("system", "custom")
    tags = run_tags(task, dm, system, cli.config.get("seed_everything"), cli.config.get("tags"))
    logger = fit_logger(cli.config_init["trainer"].get("logger"),
                        cli.config.get("experiment") or system, tags)
    try:
        results = fit_pipeline(task, dm, system, logger, FitSettings(
            cli.sections, cli.config, cli.instantiate_trainer))
    except BaseException as exc:
        # Ctrl-C or SIGTERM (see main; Lightning turns the interrupt into SystemExit), also
        # where a library caught it and raised its own error (a store's write)
        if interrupted(exc):
            close_run(logger, "KILLED")
            raise
        closed = close_run(logger, "FAILED")
        where = disk_full(exc)
        if where is None:
            raise
        raise DataError(
            f"the disk is full ({where}): free space where the MLflow store "
            f"({tracking_uri()}) and the data ({dm.root}) live, and rerun"
            + ("" if closed else "; this run could not be marked FAILED, so the next fit "
               "marks it KILLED")) from None
    if not close_run(logger, "FINISHED"):
        raise DataError("the fit finished but its MLflow run could not be closed (is the "
                        "store's disk full?); the next fit marks it KILLED")
    return results
