"""Collect safety-labelled image episodes: ``python -m safepred.collect --config conf/X.yaml``.

Reads the ``collect`` section of the config (see ``CollectConfig``), trains or loads the
configured image controllers, runs episodes (in ``num_envs`` processes) and writes them
to the episode store. A system that ``records_tubs`` (Donkey) records its episodes as Tub
v2 first, and they are then decoded into the store. Reruns resume: finished episodes are
kept, missing ones are collected.
"""

from __future__ import annotations

import json
import sys

from safepred.cli import accept_fit_keys, make_parser, parse
from safepred.collection import CollectConfig, collect, summarize
from safepred.console import quiet
from safepred.errors import run_main


def parser():
    """``python -m safepred.collect``'s parser: the ``collect`` section (and the fit's other
    sections, read past, so ``conf/<system>.yaml`` serves both)."""
    p = make_parser("python -m safepred.collect", __doc__)
    p.add_argument("--collect", type=CollectConfig, required=True,
                   help="what to collect and where (CollectConfig)")
    return accept_fit_keys(p)


def config_from_args(argv: list[str] | None) -> CollectConfig:
    """``--config a.yaml [--config b.yaml] [--collect.key=value ...]`` -> CollectConfig."""
    return parse(parser(), argv).collect


def _collect_and_summarize(argv: list[str] | None) -> None:
    cfg = parse(parser(), argv)
    store = collect(cfg.collect)
    horizons = (cfg.data or {}).get("horizons") if isinstance(cfg.data, dict) else None
    print(json.dumps(summarize(store, horizons), indent=2))


def main(argv: list[str] | None = None) -> int:
    quiet()
    return run_main(_collect_and_summarize, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    raise SystemExit(main())
