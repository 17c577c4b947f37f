"""Train, test and log a safety predictor: ``python -m safepred.fit --config conf/donkey.yaml``.

LightningCLI conventions: several ``--config`` files, dotted overrides
(``--trainer.max_epochs=1``, ``--model.predictor.init_args.latent_dim=16``), the predictor
as a nested ``class_path`` under ``model.predictor``, ``--print_config``,
``seed_everything``. The ``collect`` section runs first (it resumes), every stage the
predictor declares is trained in order (a stage already trained with the same config and
data is loaded from ``<data root>/stages``), the post-processor is fitted when testing
starts, and everything is logged to one MLflow run. This module is the command: the parser
(its sections in ``safepred.settings``), the run's lifecycle (closed once with its outcome,
SIGTERM as KILLED) and the call into ``safepred.engine.fit_pipeline``.
"""

from __future__ import annotations

import signal
import warnings
from typing import Any

from jsonargparse import ArgumentError
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

from safepred import settings
from safepred.callbacks import SaveConfigToMLflow
from safepred.cli import explain_parse_error
from safepred.console import quiet
from safepred.data.datamodule import SequenceDataModule
from safepred.engine import FitSettings, fit_pipeline, report_units, run_tags
from safepred.errors import ConfigError, DataError, disk_full, run_main
from safepred.tasks.base import SafetyTask, task_for
from safepred.tracking import close_run, fit_logger, tracking_uri


class SafepredCLI(LightningCLI):
    """LightningCLI with the fit's own sections, built and checked (and the ``collect``
    section run, feeding ``data.root``) before any class is instantiated."""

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
        self.sections = settings.prepare(self.config)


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
        ParserOnly(task_for, SequenceDataModule, run=False, args=[], **_CLI_KWARGS)
    except _Parser as got:
        return got.args[0]
    raise RuntimeError("SafepredCLI parsed without asking parse_arguments")


def make_cli(argv: list[str] | Any | None = None) -> SafepredCLI:
    """The fit's CLI for ``argv`` (as ``run`` takes it) with its task, data module and
    settings built and nothing run (what a benchmark needs to see the fit's own splits)."""
    with warnings.catch_warnings():  # a config object given beside the sweep's own argv
        warnings.filterwarnings("ignore", message="LightningCLI's args parameter")
        return SafepredCLI(task_for, SequenceDataModule, run=False, args=argv,
                           **_CLI_KWARGS)


def run(argv: list[str] | Any | None = None) -> dict[str, float]:
    """Run the whole fit; returns the test metrics. ``argv``: command-line arguments, or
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
    except (KeyboardInterrupt, SystemExit):
        # Ctrl-C or SIGTERM (see main); Lightning turns the interrupt into SystemExit
        close_run(logger, "KILLED")
        raise
    except BaseException as exc:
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
