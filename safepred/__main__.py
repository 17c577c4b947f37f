"""The ``safepred`` command: one console script, a subcommand per entry point.

    safepred fit --config conf/donkey.yaml
    safepred replay --config conf/donkey.yaml --model_uri models:/safepred-donkey@champion
    safepred sweep --help

``safepred <command> ...`` is ``python -m safepred.<module> ...``; every subcommand takes
``--config`` (repeatable), dotted overrides, ``--help`` and ``--print_config``.
"""

from __future__ import annotations

import difflib
import importlib
import sys

from safepred import __version__

#: subcommand -> the module whose ``main(argv)`` runs it, and what it does
COMMANDS = {
    "fit": ("safepred.fit", "train, calibrate, bound, test, log and register a model"),
    "collect": ("safepred.collect", "collect episodes (simulators) or read Tub v2 drives"),
    "predict": ("safepred.predict", "score recorded drives with a registered model"),
    "replay": ("safepred.replay", "run a registered monitor frame by frame over drives"),
    "report": ("safepred.report", "compare runs and sweeps from the MLflow store"),
    "export": ("safepred.export", "write a registered model as a torch-free ONNX bundle"),
    "sweep": ("safepred.sweep", "fit predictor variants over seeds and choose one"),
    "train-policy": ("safepred.train_policy", "train a stable-baselines3 controller"),
}


def usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: safepred <command> [--config FILE] [--key=value ...] [--help]", "",
             "commands:"]
    lines += [f"  {name:<{width}}  {what}" for name, (_, what) in COMMANDS.items()]
    lines += ["", "safepred <command> --help lists a command's settings; "
              "python -m <module> is the same command."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run ``safepred <command> [args]``; returns the command's exit code."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage(), file=sys.stdout if argv else sys.stderr)
        return 0 if argv else 2
    if argv[0] in ("-V", "--version"):
        print(f"safepred {__version__}")
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        close = difflib.get_close_matches(name, COMMANDS, n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        print(f"error: unknown command {name!r}{hint} (commands: {', '.join(COMMANDS)})",
              file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
