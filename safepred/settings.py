"""The fit's settings: its parser (LightningCLI with the fit's own sections beside its own),
and every check made before any data is collected or trained on (so a bad setting costs
nothing). ``make_cli`` builds the task, data module and sections of a config, and runs
nothing."""

from __future__ import annotations

import warnings
from typing import Any, Literal

from jsonargparse import ArgumentError
from lightning.pytorch import seed_everything
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

from safepred.calibration.alarm import MonitorConfig
from safepred.calibration.calibrators import CalibrationConfig
from safepred.calibration.postprocess import ConformalConfig
from safepred.callbacks import SaveConfigToMLflow
from safepred.cli import build, explain_parse_error
from safepred.collection import CollectConfig, check_root, collect
from safepred.data.datamodule import SequenceDataModule
from safepred.data.splits import MIN_UNITS
from safepred.data.store import EpisodeStore
from safepred.errors import ConfigError
from safepred.selection import MAX_FPR
from safepred.staging import EarlyStoppingConfig, check_stage_epochs
from safepred.systems import system_class
from safepred.tasks.base import task_for
from safepred.uda import UDAConfig

#: the fit's own sections beside LightningCLI's, built once before any work
SECTIONS = {"collect": CollectConfig, "calibration": CalibrationConfig,
            "conformal": ConformalConfig, "uda": UDAConfig, "early_stopping": EarlyStoppingConfig,
            "monitor": MonitorConfig}



def add_fit_arguments(parser: LightningArgumentParser) -> None:
    """The fit's own sections and settings, and the links that size the predictor from
    the data."""
    parser.add_argument("--collect", type=CollectConfig | None, default=None,
                        help="collection settings (see safepred.collection.CollectConfig)")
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
        check_root(data["root"], "data.root")
    served = (cfg.get("monitor") or {}).get("alarm_horizons")
    missing = sorted(set(served or []) - set(data["horizons"] or []))
    if missing:
        raise ConfigError(f"monitor.alarm_horizons {missing} are not among data.horizons "
                          f"{list(data['horizons'])}; serve the alarm of those horizons")



def enough_episodes(collect_cfg, block_length: int | None) -> None:
    """Refuse, before any controller is distilled or episode collected, simulated
    episodes that cannot fill the splits: with ``MIN_UNITS`` episodes or more, and no
    ``data.block_length``, whole episodes are the units, and training needs two (train
    and early stopping), cal / val / test three evaluation episodes (``assign_splits``;
    fewer episodes are cut into blocks, judged once their lengths are known)."""
    train, evaluation = collect_cfg.episodes, collect_cfg.eval_episodes
    if collect_cfg.tubs or block_length is not None or train + evaluation < MIN_UNITS:
        return
    if evaluation > 0 and (train < 2 or evaluation < 3):
        raise ConfigError(f"collect.episodes {train} and collect.eval_episodes {evaluation} "
                          "cannot fill the splits: training needs at least 2 episodes (train "
                          "and early stopping) and cal / val / test at least 3 evaluation "
                          "episodes; raise them")



def shift_possible(collect_cfg, uda) -> None:
    """The shift evaluation draws fresh episodes under a randomized appearance: refuse,
    before any work, a simulated system that has none."""
    if uda is not None and uda.enabled and not collect_cfg.tubs and \
            not system_class(collect_cfg.system).randomizes:
        raise ConfigError(f"uda.enabled draws episodes under a randomized appearance, which "
                          f"{collect_cfg.system} does not have (randomize_appearance): set "
                          "uda.enabled false")


def prepare(cfg) -> dict:
    """Build (and so check) the fit's own sections, check every setting, then collect the
    ``collect`` section's data (it resumes) and point ``data.root`` at it: all before any
    model is built. Returns the sections by name."""
    sections = {key: build(cls, cfg[key], key) if cfg.get(key) else None
                for key, cls in SECTIONS.items()}
    data = cfg["data"]
    horizons = list(data["horizons"] or [])
    if not horizons or any(int(k) != k or k < 1 for k in horizons):
        raise ConfigError(f"data.horizons must be a non-empty list of integers >= 1, got "
                          f"{horizons}; e.g. [30, 60, 90]")
    check_settings(cfg)
    check_stage_epochs(cfg.get("stage_max_epochs"))
    given = data["root"]
    if sections["collect"] is not None:
        enough_episodes(sections["collect"], data.get("block_length"))
        shift_possible(sections["collect"], sections["uda"])
        store = collect(sections["collect"])
        if given is None:
            data["root"] = str(store.root)
        # collecting (distilling a policy) draws from torch's generator: seed again, so
        # the model starts the same whether or not its data had to be collected first
        seed = cfg.get("seed_everything")
        if isinstance(seed, int) and not isinstance(seed, bool):
            seed_everything(seed, workers=True, verbose=False)
    if given is not None:
        EpisodeStore.open(given)  # a missing store: one clear error, now
    return sections


class SafepredCLI(LightningCLI):
    """LightningCLI with the fit's own sections, built and checked (and the ``collect``
    section run, feeding ``data.root``) before any class is instantiated."""

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        add_fit_arguments(parser)

    def parse_arguments(self, parser: LightningArgumentParser, args) -> None:
        """Parse, turning a bad key into one line that names the closest valid key
        (instead of jsonargparse's usage dump)."""
        parser.exit_on_error = False
        try:
            super().parse_arguments(parser, args)
        except ArgumentError as exc:
            raise ConfigError(explain_parse_error(str(exc), parser)) from None

    def before_instantiate_classes(self) -> None:
        self.sections = prepare(self.config)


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
