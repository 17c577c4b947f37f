"""Train, test and log a safety predictor: ``python -m safepred.fit --config conf/donkey.yaml``.

LightningCLI conventions: several ``--config`` files, dotted overrides
(``--trainer.max_epochs=1``, ``--model.init_args.hidden=128``), ``--print_config``,
the predictor as a nested ``class_path``/``init_args`` under ``model.predictor``
(``--model.predictor=safepred.models.CompositeLatentPredictor``,
``--model.predictor.init_args.latent_dim=16``), ``seed_everything``. The ``collect`` section
is run first (it resumes, so existing data is reused), then every stage the predictor
declares is trained in order (``safepred.staging``; a stage already trained with the same
config and data is loaded from ``<data root>/stages``). The pipeline's calibration and
conformal bounds, alarms and shift score (the task's ``PostProcessor``) are fitted by one
callback when testing starts, the pipeline is tested on the test split, and everything is
logged to one MLflow run.
"""

from __future__ import annotations

from typing import Any, Literal

from jsonargparse import ArgumentError
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI, SaveConfigCallback
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities import rank_zero_warn

from safepred.calibration.postprocess import (
    CalibrationConfig,
    ConformalConfig,
    MonitorConfig,
)
from safepred.cli import build, explain_parse_error
from safepred.collect import CollectConfig, collect
from safepred.console import quiet
from safepred.data.datamodule import SequenceDataModule
from safepred.data.store import EpisodeStore
from safepred.engine import FitSettings, fit_pipeline
from safepred.errors import ConfigError, DataError, disk_full, run_main
from safepred.keys import digest
from safepred.selection import MAX_FPR
from safepred.staging import (
    EarlyStoppingConfig,
    check_stage_epochs,
)
from safepred.tasks.base import SafetyTask
from safepred.uda import UDAConfig

#: the fit's own sections beside LightningCLI's, built once before any work
SECTIONS = {"collect": CollectConfig, "calibration": CalibrationConfig,
            "conformal": ConformalConfig, "uda": UDAConfig, "early_stopping": EarlyStoppingConfig,
            "monitor": MonitorConfig}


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
        parser.add_argument("--early_stopping", type=EarlyStoppingConfig,
                            default=EarlyStoppingConfig(),
                            help="early stopping of every stage on the stop split")
        parser.add_argument("--monitor", type=MonitorConfig, default=MonitorConfig(),
                            help="the registered monitor's alarms (max_fpr) and shift signal")
        parser.add_argument("--register", type=bool, default=True,
                            help="log the pipeline as a pyfunc model and register it")
        parser.add_argument("--alias", type=str, default="challenger",
                            help="registry alias given to the new model version")
        parser.add_argument("--champion", type=Literal["compare", "force", "never"],
                            default="compare",
                            help="move the 'champion' alias to the new version only if it "
                                 "beats the champion on the cal split of the same data "
                                 "(compare), always (force) or never")
        parser.add_argument("--max_fpr", type=float | None, default=MAX_FPR,
                            help="the selection rule's bound on the mean cal FPR (champion "
                                 "and sweep; null: F1 alone)")
        parser.add_argument("--tags", type=dict[str, str] | None, default=None,
                            help="extra run tags (a sweep sets its parent run and variant)")
        parser.add_argument("--stage_max_epochs", type=dict[str, int] | None, default=None,
                            help="per-stage max_epochs, e.g. {encoder: 500} (the paper's VAE)")
        # the predictor's sizes come from the data: horizons (how many), frames, actions
        parser.link_arguments("data.horizons", "model.horizons")
        parser.link_arguments("data.horizons", "model.predictor.init_args.horizons",
                              compute_fn=len)
        parser.link_arguments("data", "model.predictor.init_args.action_dim",
                              compute_fn=lambda dm: dm.action_dim, apply_on="instantiate")
        parser.link_arguments("data", "model.predictor.init_args.image_size",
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
        # the fit's own sections are built (and so checked) before any data is collected
        self.sections = {key: build(cls, cfg[key], key) if cfg.get(key) else None
                         for key, cls in SECTIONS.items()}
        data = cfg["data"]
        horizons = list(data["horizons"] or [])
        if not horizons or any(int(k) != k or k < 1 for k in horizons):
            raise ConfigError(f"data.horizons must be a non-empty list of integers >= 1, got "
                              f"{horizons}; e.g. [30, 60, 90]")
        check_settings(cfg)
        check_stage_epochs(cfg.get("stage_max_epochs"))
        given = data["root"]
        if self.sections["collect"] is not None:
            _enough_episodes(self.sections["collect"], data.get("block_length"))
            _shift_possible(self.sections["collect"], self.sections["uda"])
            store = collect(self.sections["collect"])
            if given is None:
                data["root"] = str(store.root)
            # collecting (distilling a policy) draws from torch's generator: seed again, so
            # the model starts the same whether or not its data had to be collected first
            seed = cfg.get("seed_everything")
            if isinstance(seed, int) and not isinstance(seed, bool):
                from lightning.pytorch import seed_everything

                seed_everything(seed, workers=True, verbose=False)
        if given is not None:
            EpisodeStore.open(given)  # a missing store: one clear error, now


def check_settings(cfg) -> None:
    """The fit's numeric settings, checked before any data is collected or trained on."""
    data, trainer = cfg["data"], cfg["trainer"]
    if data["window"] < 1:
        raise ConfigError(f"data.window must be >= 1, got {data['window']}")
    if data["batch_size"] < 1:
        raise ConfigError(f"data.batch_size must be >= 1, got {data['batch_size']}")
    if data["num_workers"] < 0:
        raise ConfigError(f"data.num_workers must be >= 0, got {data['num_workers']}")
    splits = list(data["splits"])
    if len(splits) != 4 or min(splits) < 0 or abs(sum(splits) - 1) > 1e-6:
        raise ConfigError(f"data.splits must be 4 fractions >= 0 (train, cal, val, test) that "
                          f"sum to 1, got {splits}; e.g. [0.4, 0.15, 0.3, 0.15]")
    if not 0 <= data["stop_fraction"] < 1:
        raise ConfigError(f"data.stop_fraction must be in [0, 1), got {data['stop_fraction']}")
    if data["block_length"] is not None and data["block_length"] < 1:
        raise ConfigError(f"data.block_length must be >= 1 or null, got {data['block_length']}")
    epochs = trainer.get("max_epochs")
    if epochs is not None and epochs != -1 and epochs < 1:
        raise ConfigError(f"trainer.max_epochs must be >= 1 (or -1: no limit), got {epochs}")
    steps = trainer.get("max_steps")
    if steps is not None and steps != -1 and steps < 1:
        raise ConfigError(f"trainer.max_steps must be >= 1 (or -1: no limit), got {steps}")
    if data["root"] is not None:
        from safepred.collect import check_root

        check_root(data["root"], "data.root")


def _run_tags(cli: SafepredCLI, task: SafetyTask, dm: SequenceDataModule, system: str
              ) -> dict[str, str]:
    """The run's tags: the system, the data's labels and what the predictor is made of."""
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
            "seed": str(cli.config.get("seed_everything")),
            # what the selection split is made of: models with equal keys are comparable
            "data_key": digest({"data": dm.cache_key(), "split": "cal"}),
            **(cli.config.get("tags") or {}),
            "encoder": parts.get("encoder", "none"),
            "forecaster": str(args.get("forecaster", "none")),
            "evaluator": parts.get("evaluator", f"{args.get('kind', 'cnn')} (monolithic)")}


_CLI_KWARGS = {"save_config_callback": SaveConfigToMLflow,
               "save_config_kwargs": {"save_to_log_dir": False},
               "parser_kwargs": {"prog": "python -m safepred.fit", "description": __doc__}}


class _Parser(Exception):
    """Carries the fit's parser out of ``SafepredCLI`` before it parses anything."""


def parser() -> LightningArgumentParser:
    """The fit's own parser, built as the fit builds it (for the commands that read a fit
    config past its sections, and for the sweep, which adds its settings to it)."""

    class ParserOnly(SafepredCLI):
        def parse_arguments(self, parser, args) -> None:
            raise _Parser(parser)

    try:
        ParserOnly(SafetyTask, SequenceDataModule, run=False, args=[], **_CLI_KWARGS)
    except _Parser as got:
        return got.args[0]
    raise RuntimeError("SafepredCLI parsed without asking parse_arguments")


def _shift_possible(collect_cfg, uda) -> None:
    """The shift evaluation draws fresh episodes under a randomized appearance: refuse,
    before any work, a simulated system that has none."""
    from safepred.systems import system_class

    if uda is not None and uda.enabled and not collect_cfg.tubs and \
            not system_class(collect_cfg.system).randomizes:
        raise ConfigError(f"uda.enabled draws episodes under a randomized appearance, which "
                          f"{collect_cfg.system} does not have (randomize_appearance): set "
                          "uda.enabled false")


def _enough_episodes(collect_cfg, block_length: int | None) -> None:
    """Refuse, before any controller is distilled or episode collected, simulated
    episodes that cannot fill the splits: with ``MIN_UNITS`` episodes or more, and no
    ``data.block_length``, whole episodes are the units, and training needs two (train
    and early stopping), cal / val / test three evaluation episodes (``assign_splits``;
    fewer episodes are cut into blocks, judged once their lengths are known)."""
    from safepred.data.splits import MIN_UNITS

    train, evaluation = collect_cfg.episodes, collect_cfg.eval_episodes
    if collect_cfg.tubs or block_length is not None or train + evaluation < MIN_UNITS:
        return
    if evaluation > 0 and (train < 2 or evaluation < 3):
        raise ConfigError(f"collect.episodes {train} and collect.eval_episodes {evaluation} "
                          "cannot fill the splits: training needs at least 2 episodes (train "
                          "and early stopping) and cal / val / test at least 3 evaluation "
                          "episodes; raise them")


def make_cli(argv: list[str] | Any | None = None) -> SafepredCLI:
    """The fit's CLI for ``argv`` (as ``run`` takes it) with its task, data module and
    settings built and nothing run (what a benchmark needs to see the fit's own splits)."""
    import warnings

    with warnings.catch_warnings():  # a config object given beside the sweep's own argv
        warnings.filterwarnings("ignore", message="LightningCLI's args parameter")
        return SafepredCLI(SafetyTask, SequenceDataModule, run=False, args=argv,
                           **_CLI_KWARGS)


def run(argv: list[str] | Any | None = None) -> dict[str, float]:
    """Run the whole fit; returns the test metrics. ``argv``: command-line arguments, or
    a config object (a dict, or the Namespace a fit parser gives, as the sweep passes)."""
    cli = make_cli(argv)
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
    system = dm.store.manifest.get("name") or dm.store.manifest.get("system", "custom")
    logger = make_logger_for(cli, system, _run_tags(cli, task, dm, system))
    try:
        results = fit_pipeline(task, dm, system, logger, FitSettings(
            cli.sections, cli.config, cli.instantiate_trainer))
    except (KeyboardInterrupt, SystemExit):
        # Ctrl-C or SIGTERM (see main); Lightning turns the interrupt into SystemExit
        _close(logger, "KILLED")
        raise
    except BaseException as exc:
        closed = _close(logger, "FAILED")
        where = disk_full(exc)
        if where is None:
            raise
        from safepred.tracking import tracking_uri

        raise DataError(
            f"the disk is full ({where}): free space where the MLflow store "
            f"({tracking_uri()}) and the data ({dm.root}) live, and rerun"
            + ("" if closed else "; this run could not be marked FAILED, so the next fit "
               "marks it KILLED")) from None
    if not _close(logger, "FINISHED"):
        raise DataError("the fit finished but its MLflow run could not be closed (is the "
                        "store's disk full?); the next fit marks it KILLED")
    return results


def _close(logger, status: str) -> bool:
    """End the fit's MLflow run once, with its outcome (other loggers end on their own);
    False when the store refused (a failure to record the end never hides its cause)."""
    if isinstance(logger, MLFlowLogger) and hasattr(logger, "close"):
        try:
            logger.close(status)
        except Exception:
            return False
    return True


def make_logger_for(cli: SafepredCLI, system: str, tags: dict[str, str]):
    """The run's MLflow logger unless the config sets its own ``trainer.logger``."""
    from safepred.tracking import make_logger

    given = cli.config_init["trainer"].get("logger")
    if given not in (None, True):
        return given
    name = f"{system}-{tags.get('model', 'model')}-seed{tags.get('seed')}"
    if tags.get("variant"):
        name = f"{system}-{tags['variant']}-seed{tags.get('seed')}"
    return make_logger(cli.config.get("experiment") or system, tags, run_name=name)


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
