"""One command-line convention for every entry point: jsonargparse, as LightningCLI uses.

Every command takes several ``--config`` files, dotted overrides (``--collect.episodes=4``),
``--help`` and ``--print_config``; typed sections are dataclasses, parsed and built once;
a bad key or value is one line that names the closest valid key.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import inspect
import re
from argparse import SUPPRESS, RawDescriptionHelpFormatter
from typing import Any, TypeVar

from jsonargparse import (
    ActionConfigFile,
    ArgumentError,
    ArgumentParser,
    DefaultHelpFormatter,
    Namespace,
)

from safepred.errors import ConfigError, SafepredError

T = TypeVar("T")

def make_parser(prog: str, description: str | None) -> ArgumentParser:
    """A parser with ``--config`` (repeatable) and ``--print_config``. A command that
    reads the fit's config files defines its own arguments, then calls
    ``accept_fit_keys`` (so one ``conf/<system>.yaml`` serves every command)."""
    class Formatter(DefaultHelpFormatter, RawDescriptionHelpFormatter):
        pass

    parser = ArgumentParser(prog=prog, description=description, exit_on_error=False,
                            formatter_class=Formatter)
    parser.add_argument("--config", action=ActionConfigFile,
                        help="a YAML config file (repeatable; later files override)")
    return parser


#: the top-level sections of a fit config, as ``safepred.fit.parser()`` defines them (a test
#: holds the two equal): the commands that read the same config files read past them
FIT_SECTIONS = ("alias", "calibration", "champion", "collect", "conformal", "data",
                "early_stopping", "experiment", "lr_scheduler", "max_fpr", "model", "monitor",
                "optimizer", "register", "seed_everything", "stage_max_epochs", "tags",
                "trainer", "uda")


def accept_fit_keys(parser: ArgumentParser) -> ArgumentParser:
    """Accept (and ignore) the fit config's top-level keys that ``parser`` has no argument
    for: they are read by ``safepred fit`` (kept out of ``--help``)."""
    own = {a.dest.split(".")[0] for a in parser._actions}
    for key in FIT_SECTIONS:
        if key not in own:
            parser.add_argument(f"--{key}", type=Any, default=None, help=SUPPRESS)
    return parser


def parse(parser: ArgumentParser, argv: list[str] | None) -> Namespace:
    """Parse ``argv`` and build its typed sections; one clear error for bad input."""
    try:
        cfg = parser.parse_args(argv)
    except ArgumentError as exc:
        raise ConfigError(explain_parse_error(str(exc), parser)) from None
    return instantiate(parser, cfg)


def instantiate(parser: ArgumentParser, cfg: Namespace) -> Namespace:
    """``parser.instantiate(cfg)``, with a setting check's own message (e.g. a dataclass
    ``__post_init__``) raised as it is instead of jsonargparse's union report."""
    try:
        return parser.instantiate(cfg)
    except (ValueError, TypeError) as exc:
        raise _own_error(exc) from None


def build(cls: type[T], value: Any, key: str) -> T:
    """Build the dataclass ``cls`` of config section ``key`` from a mapping (or the parsed
    namespace) the same way the commands do: types checked, unknown keys refused."""
    parser = ArgumentParser(exit_on_error=False)
    parser.add_argument(f"--{key}", type=cls, required=True)
    if isinstance(value, Namespace):
        value = value.as_dict()
    try:
        cfg = parser.parse_object({key: _plain(value)})
    except ArgumentError as exc:
        raise ConfigError(explain_parse_error(str(exc), parser)) from None
    return instantiate(parser, cfg)[key]


def _plain(value: Any) -> Any:
    """Dataclasses inside ``value`` as mappings (jsonargparse leaves defaults as objects)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Namespace):
        return _plain(value.as_dict())
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _own_error(exc: BaseException) -> ConfigError:
    seen = exc
    while seen is not None:
        if isinstance(seen, SafepredError):
            return seen if isinstance(seen, ConfigError) else ConfigError(str(seen))
        seen = seen.__cause__ or seen.__context__
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    own = [ln[2:] for ln in lines if ln.startswith("- ") and "Expected a <class 'NoneType'>"
           not in ln]
    return ConfigError(" ".join(own or lines[:3])[:600])


def explain_parse_error(message: str, parser: ArgumentParser) -> str:
    """One line for a parse error: the bad key and the closest valid one."""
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
        owner = re.search(r'Parser key "([\w.]+)"', message)
        where = f"{owner.group(1) if owner else 'model'}.init_args"
        module, name = path.rsplit(".", 1)
        params = [p for p in inspect.signature(
            getattr(importlib.import_module(module), name)).parameters if p != "self"]
        close = difflib.get_close_matches(key, params, n=1, cutoff=0.5)
        hint = f"did you mean '{where}.{close[0]}'?" if close else f"valid: {params}"
        return f"unknown config key '{where}.{key}' for {name}; {hint}"
    bad = re.search(r'Parser key "([\w.]+)":.*?class_path \'([\w.]+)\'(?!:\s*Option)', message,
                    re.S)
    if bad and "not accessible" in message:
        key, path = bad.groups()
        # the models (torch) only to name a bad predictor key's choices
        from safepred.models import SafetyPredictor
        from safepred.models.spec import BUILDABLE

        known = sorted(f"{c.__module__}.{n}" for n, c in BUILDABLE.items()
                       if issubclass(c, SafetyPredictor))
        return f"{key}: no class {path!r}; the predictors are {', '.join(known)}"
    bad = re.search(r"Group '([\w.]+)' does not accept option '(\w+)'", message)
    if bad:
        message = f"Key '{bad.group(1)}.{bad.group(2)}' is not expected"
    bad = re.search(r"Key '([\w.]+)' is not expected", message)
    if bad:
        key = bad.group(1)
        close = difflib.get_close_matches(key, options, n=1, cutoff=0.6)
        return f"unknown config key {key!r}" + (f"; did you mean {close[0]!r}?" if close else
                                                "; see --help for the valid keys")
    bad = re.search(r'required: ([\w.,\s"]+)', message) or \
        re.search(r'Key "([\w.]+)" is required', message)
    if bad:
        return f"missing required setting {bad.group(1).strip()}; see --help"
    lines = [ln.strip() for ln in message.splitlines() if ln.strip()]
    return " ".join(lines[:6])[:600]
