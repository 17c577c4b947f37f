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

This module is the command: the parser (its sections in ``safepred.settings``), the run's
lifecycle (opened, closed once with its outcome, SIGTERM as KILLED) and the call into
``safepred.engine.fit_pipeline``, which does the work.
"""

from __future__ import annotations

import signal
import warnings
from typing import Any

from jsonargparse import ArgumentError
from lightning.pytorch import seed_everything
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI, SaveConfigCallback
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities import rank_zero_warn

from safepred import settings
from safepred.cli import build, explain_parse_error
from safepred.collect import collect
from safepred.console import quiet
from safepred.data.datamodule import SequenceDataModule
from safepred.data.store import EpisodeStore
from safepred.engine import FitSettings, fit_pipeline, run_tags
from safepred.errors import ConfigError, DataError, disk_full, run_main
from safepred.staging import check_stage_epochs
from safepred.tasks.base import SafetyTask
from safepred.tracking import make_logger, tracking_uri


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
        settings.add_fit_arguments(parser)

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
                         for key, cls in settings.SECTIONS.items()}
        data = cfg["data"]
        horizons = list(data["horizons"] or [])
        if not horizons or any(int(k) != k or k < 1 for k in horizons):
            raise ConfigError(f"data.horizons must be a non-empty list of integers >= 1, got "
                              f"{horizons}; e.g. [30, 60, 90]")
        settings.check_settings(cfg)
        check_stage_epochs(cfg.get("stage_max_epochs"))
        given = data["root"]
        if self.sections["collect"] is not None:
            settings.enough_episodes(self.sections["collect"], data.get("block_length"))
            settings.shift_possible(self.sections["collect"], self.sections["uda"])
            store = collect(self.sections["collect"])
            if given is None:
                data["root"] = str(store.root)
            # collecting (distilling a policy) draws from torch's generator: seed again, so
            # the model starts the same whether or not its data had to be collected first
            seed = cfg.get("seed_everything")
            if isinstance(seed, int) and not isinstance(seed, bool):
                seed_everything(seed, workers=True, verbose=False)
        if given is not None:
            EpisodeStore.open(given)  # a missing store: one clear error, now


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


def make_cli(argv: list[str] | Any | None = None) -> SafepredCLI:
    """The fit's CLI for ``argv`` (as ``run`` takes it) with its task, data module and
    settings built and nothing run (what a benchmark needs to see the fit's own splits)."""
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
    logger = make_logger_for(cli, system, run_tags(task, dm, system, cli.config.get(
        "seed_everything"), cli.config.get("tags")))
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
    given = cli.config_init["trainer"].get("logger")
    if given not in (None, True):
        return given
    name = f"{system}-{tags.get('model', 'model')}-seed{tags.get('seed')}"
    if tags.get("variant"):
        name = f"{system}-{tags['variant']}-seed{tags.get('seed')}"
    return make_logger(cli.config.get("experiment") or system, tags, run_name=name)


def main(argv: list[str] | None = None) -> int:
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
