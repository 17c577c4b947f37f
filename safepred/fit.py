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

from safepred.console import quiet
from safepred.engine import fit as run
from safepred.errors import run_main
from safepred.settings import make_cli, parser

__all__ = ["main", "make_cli", "parser", "run"]  # run: the fit as a function, for notebooks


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
