"""Train, test and log a safety predictor: ``python -m safepred.fit --config conf/donkey.yaml``.

LightningCLI conventions: several ``--config`` files, dotted overrides
(``--trainer.max_epochs=1``, ``--model.init_args.hidden=128``), ``--print_config``,
``class_path``/``init_args`` for the model, ``seed_everything``. The ``collect`` section
is run first (it resumes, so existing data is reused), then every stage the predictor
needs is trained in order (encoder -> forecaster -> evaluator); a stage already trained
with the same config and data is loaded from ``<data root>/stages`` instead. Finally the
full pipeline is tested on the test split and everything is logged to one MLflow run.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from jsonargparse import ArgumentError
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI, SaveConfigCallback
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities import rank_zero_warn

from safepred.callbacks import (
    CalibrationCallback,
    CalibrationConfig,
    ConformalCallback,
    ConformalConfig,
)
from safepred.collect import CollectConfig, collect
from safepred.config import digest, from_dict
from safepred.console import quiet
from safepred.data.datamodule import SequenceDataModule, uint8_to_chw
from safepred.data.latents import cache_latents
from safepred.data.store import EpisodeStore
from safepred.errors import ConfigError, run_main
from safepred.tasks.base import SafetyTask
from safepred.uda import UDAConfig, shifted_store, uda_report


class SaveConfigToMLflow(SaveConfigCallback):
    """Save the resolved config as ``config.yaml`` of the MLflow run (LightningCLI's own
    callback asserts a log_dir, which MLFlowLogger on sqlite has not)."""

    _saved: set[str] = set()

    def save_config(self, trainer, pl_module, stage: str) -> None:
        logger = trainer.logger
        if not isinstance(logger, MLFlowLogger) or logger.run_id in self._saved:
            return
        text = self.parser.dump(self.config, skip_none=False)
        logger.experiment.log_text(logger.run_id, text, "config.yaml")
        self._saved.add(logger.run_id)


class SafepredCLI(LightningCLI):
    """LightningCLI with a ``collect`` section whose store feeds ``data.root``."""

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        parser.add_argument("--collect", type=CollectConfig | None, default=None,
                            help="collection settings (see safepred.collect.CollectConfig)")
        parser.add_argument("--experiment", type=str | None, default=None,
                            help="MLflow experiment (default: the system's name)")
        parser.add_argument("--calibration", type=CalibrationConfig,
                            default=CalibrationConfig(), help="calibrator selection")
        parser.add_argument("--conformal", type=ConformalConfig, default=ConformalConfig(),
                            help="conformal bounds (alpha, Q, M, N, methods)")
        parser.add_argument("--uda", type=UDAConfig, default=UDAConfig(),
                            help="shift evaluation of the evaluators (composite image model)")
        parser.add_argument("--register", type=bool, default=True,
                            help="log the pipeline as a pyfunc model and register it")
        parser.add_argument("--alias", type=str, default="champion",
                            help="registry alias given to the new model version")
        parser.add_argument("--stage_max_epochs", type=dict[str, int] | None, default=None,
                            help="per-stage max_epochs, e.g. {encoder: 500} (the paper's VAE)")
        parser.link_arguments("data.horizons", "model.init_args.horizons")
        parser.link_arguments("data", "model.init_args.action_dim",
                              compute_fn=lambda dm: dm.action_dim, apply_on="instantiate")
        parser.link_arguments("data", "model.init_args.image_size",
                              compute_fn=lambda dm: dm.image_size, apply_on="instantiate")

    def parse_arguments(self, parser: LightningArgumentParser, args) -> None:
        """Parse, turning a bad key into one line that names the closest valid key
        (instead of jsonargparse's usage dump)."""
        parser.exit_on_error = False
        try:
            super().parse_arguments(parser, args)
        except ArgumentError as exc:
            raise ConfigError(explain_parse_error(str(exc), parser)) from None

    def before_instantiate_classes(self) -> None:
        cfg = self.config
        # settings are checked where they are declared, before any data is collected
        for key, cls in (("calibration", CalibrationConfig), ("conformal", ConformalConfig),
                         ("uda", UDAConfig)):
            from_dict(cls, _plain(cfg[key]), key)
        data = cfg["data"]
        horizons = list(data["horizons"] or [])
        if not horizons or any(int(k) != k or k < 1 for k in horizons):
            raise ConfigError(f"data.horizons must be a non-empty list of integers >= 1, got "
                              f"{horizons}; e.g. [30, 60, 90]")
        if data["window"] < 1:
            raise ConfigError(f"data.window must be >= 1, got {data['window']}")
        self.collect_config = None
        given = cfg["data"]["root"]
        if cfg.get("collect"):
            self.collect_config = from_dict(CollectConfig, _plain(cfg["collect"]), "collect")
            store = collect(self.collect_config)
            if given is None:
                cfg["data"]["root"] = str(store.root)
        if given is not None:
            EpisodeStore.open(given)  # a missing store: one clear error, now


def explain_parse_error(message: str, parser) -> str:
    """One line for a parse error: the bad key and the closest valid one."""
    import difflib
    import importlib
    import inspect
    import re

    options = sorted({o.lstrip("-") for o in getattr(parser, "_option_string_actions", {})
                      if o.startswith("--")})
    bad = re.search(r"unrecognized arguments: (\S+)", message)
    if bad:
        key = bad.group(1).lstrip("-").split("=")[0]
        close = difflib.get_close_matches(key, options, n=1, cutoff=0.6)
        return f"unknown config key {key!r}" + (f"; did you mean {close[0]!r}?" if close else
                                                "; see --help for the valid keys")
    bad = re.search(r"class_path '([\w.]+)':\s*Option '(\w+)' is not accepted", message)
    if bad:
        path, key = bad.groups()
        module, name = path.rsplit(".", 1)
        params = [p for p in inspect.signature(
            getattr(importlib.import_module(module), name)).parameters if p != "self"]
        close = difflib.get_close_matches(key, params, n=1, cutoff=0.5)
        hint = f"did you mean 'model.init_args.{close[0]}'?" if close else \
            f"valid: {params}"
        return f"unknown config key 'model.init_args.{key}' for {name}; {hint}"
    bad = re.search(r"Key '([\w.]+)' is not expected", message)
    if bad:
        key = bad.group(1)
        close = difflib.get_close_matches(key, options, n=1, cutoff=0.6)
        return f"unknown config key {key!r}" + (f"; did you mean {close[0]!r}?" if close else "")
    lines = [ln.strip() for ln in message.splitlines() if ln.strip()]
    return " ".join(lines[:6])[:600]


def _plain(value: Any) -> Any:
    """A jsonargparse Namespace (or dataclass) as plain dicts and lists, all the way down
    (jsonargparse leaves defaults such as ``collect.controllers`` as dataclass objects)."""
    if hasattr(value, "as_dict"):
        value = value.as_dict()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _part_tags(task: SafetyTask) -> dict[str, str]:
    """Which encoder, forecaster and evaluator the predictor is made of."""
    p, hp = task.predictor, dict(task.hparams)
    encoder = getattr(p, "encoder", None)
    evaluator = getattr(p, "evaluator", None)
    if evaluator is None:
        evaluator = f"{hp.get('kind', 'cnn')} (monolithic)"
    return {"encoder": type(encoder).__name__ if encoder is not None else "none",
            "forecaster": str(hp.get("forecaster", "none")),
            "evaluator": evaluator if isinstance(evaluator, str) else type(evaluator).__name__}


def _encode_fn(task: SafetyTask):
    encoder = task.predictor.encoder.eval()

    @torch.no_grad()
    def encode(images):
        x = uint8_to_chw(images)
        codes = encoder.codes(x) if hasattr(encoder, "codes") else None
        z = encoder.embed(codes) if codes is not None else encoder.encode(x)
        return z.numpy(), None if codes is None else codes.numpy()

    return encode


def run(argv: list[str] | None = None) -> dict[str, float]:
    """Run the whole fit; returns the test metrics."""
    cli = SafepredCLI(SafetyTask, SequenceDataModule, subclass_mode_model=True, run=False,
                      save_config_callback=SaveConfigToMLflow,
                      save_config_kwargs={"save_to_log_dir": False}, args=argv)
    task: SafetyTask = cli.model
    dm: SequenceDataModule = cli.datamodule
    dm.setup()
    few = {s: dm.units_in(s) for s in ("cal", "val") if dm.units_in(s) < 8}
    if few:
        rank_zero_warn(f"only {few} episodes (or blocks) in the cal/val splits: calibrator "
                       "choice and conformal bounds rest on few independent episodes; collect "
                       "more (collect.eval_episodes)")
    print("[safepred] units per split: " + ", ".join(
        f"{s} {dm.units_in(s)}" for s in ("train", "stop", "cal", "val", "test")))
    store = dm.store
    system = store.manifest.get("system", "custom")
    model_cfg = cli.config["model"]
    pipeline = "composite" if "forecaster" in task.stages else "monolithic"
    tags = {"system": system, "pipeline": pipeline,
            "model": str(model_cfg["class_path"]).rsplit(".", 1)[-1],
            "horizons": ",".join(map(str, dm.horizons)), "label": dm.label,
            "episode_ends": "failure absorbing, time limit / end of recording masked",
            "balance": "class weights per horizon" if dm.balance else "none",
            "seed": str(cli.config.get("seed_everything")), **_part_tags(task)}
    logger = make_logger_for(cli, system, tags)
    try:
        results = _pipeline(cli, task, dm, store, system, logger)
    except (KeyboardInterrupt, SystemExit):
        # Ctrl-C or SIGTERM (see main); Lightning turns the interrupt into SystemExit
        _close(logger, "KILLED")
        raise
    except BaseException:
        _close(logger, "FAILED")
        raise
    _close(logger, "FINISHED")
    return results


def _close(logger, status: str) -> None:
    """End the fit's MLflow run once, with its outcome."""
    if hasattr(logger, "close"):
        logger.close(status)


def _pipeline(cli: SafepredCLI, task: SafetyTask, dm: SequenceDataModule, store, system: str,
              logger) -> dict[str, Any]:
    """Train every stage, calibrate, bound, test, register: the fit inside its run."""
    data_key = {"store": store.manifest.get("config"), "episodes": dm.names, "window": dm.window,
                "horizons": dm.horizons, "label": dm.label, "splits": dm.splits, "seed": dm.seed,
                "stop_fraction": dm.stop_fraction, "block_length": dm.block_length,
                "balance": dm.balance, "labels": "censored/1"}
    trainer_key = {k: v for k, v in dict(cli.config["trainer"]).items()
                   if k in ("max_epochs", "max_steps", "limit_train_batches", "fast_dev_run")}
    stage_dir = Path(dm.root).parent / "stages" if cli.config.get("collect") else \
        Path(dm.root) / "stages"
    latent_dir = None
    keys: dict[str, str] = {}
    for stage in task.stages:
        # a stage's key covers only what decides its weights, so changing an evaluator
        # setting reuses the encoder and forecaster already trained
        keys[stage] = key = digest({
            "data": data_key, "stage": stage, **task.stage_spec(stage),
            "inputs": {s: keys[s] for s in task.stage_inputs(stage)}, "trainer": trainer_key,
            "seed": cli.config.get("seed_everything"),
            "epochs": (cli.config.get("stage_max_epochs") or {}).get(stage)})
        ckpt = stage_dir / f"{stage}-{key}.pt"
        task.stage = stage
        # early stopping and checkpoints read the stop split: val is kept for the bounds
        if stage == "encoder":
            dm.use_latents(None)
            loaders = dm.train_dataloader(), dm.stop_dataloader()
        elif stage == "evaluator":
            n = getattr(task, "out_steps", 1)
            latent = latent_dir if hasattr(task.predictor.evaluator, "rnn") else None
            ds = dm.evaluator_datasets(n if latent else 1, latent)
            loaders = dm.loader(ds["train"], True), dm.loader(ds["stop"], False)
        else:
            dm.use_latents(latent_dir, getattr(task, "out_steps", 1))
            loaders = dm.train_dataloader(), dm.stop_dataloader()
        if ckpt.is_file():
            task.stage_module(stage).load_state_dict(torch.load(ckpt, weights_only=True))
            print(f"[safepred] stage {stage}: reusing {ckpt}")
        else:
            epochs = (cli.config.get("stage_max_epochs") or {}).get(stage)
            _fit_stage(cli, task, logger, loaders, ckpt, epochs)
        if stage == "encoder":
            latent_dir = cache_latents(store, _encode_fn(task), stage_dir / f"latents-{key}")
    # cal, val and test are scored over the cached latents: each frame is encoded once
    # per episode, not once per window it appears in
    dm.use_latents(latent_dir, getattr(task, "out_steps", 1))
    task.stage = task.stages[-1]
    cal_cfg = _plain(cli.config["calibration"])
    conf_cfg = _plain(cli.config["conformal"])
    callbacks = [CalibrationCallback(dm.cal_dataloader(), **cal_cfg),
                 ConformalCallback(dm.bounds_dataloader(), **conf_cfg)]
    tester = cli.instantiate_trainer(logger=logger, callbacks=callbacks)
    tester.test(task, dataloaders=dm.test_dataloader(), verbose=False)
    dm.use_latents(None)
    summary = dm.summary()
    results = dict(summary)
    results.update(getattr(task, "test_results", {}))
    results.update(getattr(task, "calibration_results", {}))
    results["calibrators"] = [c.name for c in task.calibrators]
    uda_cfg = from_dict(UDAConfig, _plain(cli.config["uda"]), "uda")
    if uda_cfg.enabled and tester.is_global_zero:
        results.update(_uda(cli, task, dm, store, latent_dir, logger, uda_cfg))
    if tester.is_global_zero:
        if isinstance(logger, MLFlowLogger):
            logger.experiment.set_tag(logger.run_id, "uda", "memo" if uda_cfg.enabled else "none")
            for key, value in summary.items():
                if value == value:  # not NaN
                    logger.experiment.log_metric(logger.run_id, key, value)
            if cli.config.get("register"):
                results["model_uri"] = _register(task, dm, system, logger, cli.config["alias"])
        print(json.dumps(results, indent=2))
    return results


def _uda(cli, task, dm, store, latent_dir, logger, cfg: UDAConfig) -> dict[str, float]:
    """Normal/OOD/Mix F1 and FPR of the image, latent and MEMO image evaluators."""
    from safepred.errors import ConfigError
    from safepred.models.evaluators import CNNEvaluator
    from safepred.tasks.composite import CompositeLatentTask

    evaluator = getattr(task.predictor, "evaluator", None)
    if not isinstance(evaluator, CNNEvaluator) or latent_dir is None:
        raise ConfigError("uda needs a model with a VAE and a CNN image evaluator: use "
                          "--config conf/variants/composite_image.yaml")
    # a latent evaluator on the same (frozen) encoder, trained on true latents of real frames
    lat = CompositeLatentTask(dm.horizons, latent_dim=task.predictor.encoder.latent_dim,
                              image_size=dm.image_size, action_dim=dm.action_dim)
    lat.predictor.encoder.load_state_dict(task.predictor.encoder.state_dict())
    lat.stage = "evaluator"
    ds = dm.evaluator_datasets(1, latent_dir)
    ckpt = Path(latent_dir).parent / f"uda-latent-evaluator-{Path(latent_dir).name}.pt"
    if ckpt.is_file():
        lat.stage_module("evaluator").load_state_dict(torch.load(ckpt, weights_only=True))
    else:
        # its own hyperparameters would clash with the run's: train it unlogged
        _fit_stage(cli, lat, False, (dm.loader(ds["train"], True), dm.loader(ds["stop"], False)),
                   ckpt)
    ood = shifted_store(cli.collect_config, cfg.ood_episodes) \
        if cli.collect_config is not None and not cli.collect_config.tubs else None
    test_names = [dm.names[i] for i in dm.episode_splits["test"]]
    out = uda_report(task.predictor.encoder, evaluator, lat.predictor.evaluator, store,
                     test_names, ood, cfg)
    if isinstance(logger, MLFlowLogger):
        for key, value in out.items():
            if value == value:  # not NaN
                logger.experiment.log_metric(logger.run_id, key, float(value))
    return out


def _register(task: SafetyTask, dm: SequenceDataModule, system: str, logger, alias: str) -> str:
    """Package predictor + calibrators + bounds as one pyfunc model and register it."""
    import numpy as np

    from safepred.monitor import SafetyMonitor
    from safepred.tracking import log_monitor

    monitor = SafetyMonitor(task.predictor, dm.horizons, dm.window, dm.image_size,
                            dm.action_dim, task.calibrators,
                            task.bounds.get("valid", next(iter(task.bounds.values()))),
                            task.threshold, {"system": system, "label": dm.label,
                                             "model": type(task).__name__})
    ep = dm.store.load(dm.names[int(dm.episode_splits["test"][0])])
    example = {"images": np.ascontiguousarray(ep.images[: dm.window])[None],
               "actions": np.ascontiguousarray(ep.actions[: dm.window])[None]}
    return log_monitor(monitor, logger.run_id, system, alias, example)


def make_logger_for(cli: SafepredCLI, system: str, tags: dict[str, str]):
    """The run's MLflow logger unless the config sets its own ``trainer.logger``."""
    from safepred.tracking import make_logger

    given = cli.config_init["trainer"].get("logger")
    if given not in (None, True):
        return given
    return make_logger(cli.config.get("experiment") or system, tags)


def _fit_stage(cli: SafepredCLI, task: SafetyTask, logger, loaders, ckpt: Path,
               max_epochs: int | None = None) -> None:
    monitor = task.monitor()
    with tempfile.TemporaryDirectory() as tmp:
        best = ModelCheckpoint(dirpath=tmp, filename="best", monitor=monitor, mode="min",
                               save_top_k=1, enable_version_counter=False)
        early = EarlyStopping(monitor=monitor, patience=15, min_delta=1e-4, mode="min")
        extra = {} if max_epochs is None else {"max_epochs": max_epochs}
        trainer = cli.instantiate_trainer(logger=logger, callbacks=[best, early], **extra)
        trainer.fit(task, train_dataloaders=loaders[0], val_dataloaders=loaders[1])
        if best.best_model_path:
            state = torch.load(best.best_model_path, weights_only=False, map_location="cpu")
            task.load_state_dict(state["state_dict"])
        if trainer.is_global_zero:
            ckpt.parent.mkdir(parents=True, exist_ok=True)
            tmp_ckpt = ckpt.with_name(f".tmp-{ckpt.name}-{os.getpid()}")
            torch.save(task.stage_module(task.stage).state_dict(), tmp_ckpt)
            tmp_ckpt.replace(ckpt)


def main(argv: list[str] | None = None) -> int:
    import signal

    def terminated(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    # a plain `kill` ends the run as KILLED in MLflow instead of leaving it RUNNING
    previous = signal.signal(signal.SIGTERM, terminated)
    quiet()
    try:
        return run_main(run, argv)
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    raise SystemExit(main())
