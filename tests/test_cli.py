"""Every entry point follows one convention (jsonargparse): --help lists the settings and
exits 0, --print_config prints them, a typo is one line naming the closest key."""

import importlib
from pathlib import Path

import pytest

COMMANDS = {"safepred.collect": ["--collect.episodes", "--collect.tubs"],
            "safepred.predict": ["--model", "--tub", "--label.key", "--label.csv"],
            "safepred.report": ["--experiment", "--metric", "--sort", "--all"],
            "safepred.controllers.sb3": ["--system", "--steps", "--out"]}


@pytest.mark.parametrize("module", COMMANDS)
def test_help_lists_the_settings_and_exits_0(module, capsys):
    main = importlib.import_module(module).main
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: python -m {module}")
    for option in ["--config", "--print_config", *COMMANDS[module]]:
        assert option in out, option


def test_print_config_and_a_typo(capsys):
    from safepred.report import main

    assert main(["--experiment", "donkey", "--print_config"]) == 0
    assert "experiment: donkey" in capsys.readouterr().out
    assert main(["--experimnt", "donkey"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "did you mean 'experiment'" in err


README = (Path(__file__).parents[1] / "README.md").read_text()


def _readme_commands(text: str) -> list[str]:
    """Every ``python -m safepred.*`` command the README gives, in a code block (a line,
    with its ``\\`` continuations) or inline in the prose (with arguments)."""
    import re

    blocks, prose, current, inside = [], [], [], False
    for line in text.splitlines():
        if line.strip().startswith("```"):
            if inside:
                blocks.append("\n".join(current))
                current = []
            inside = not inside
        elif inside:
            current.append(line)
        else:
            prose.append(line)
    commands = []
    for block in blocks:
        for line in block.replace("\\\n", " ").splitlines():
            line = line.strip().removeprefix("$ ")
            if line.startswith("python -m safepred."):
                commands.append(line.split(" #")[0].strip())
    for span in re.findall(r"`([^`]*python -m safepred\.[^`]*)`", "\n".join(prose)):
        if len(span.split()) > 3:  # a bare `python -m safepred.monitor` names it, runs nothing
            commands.append(" ".join(span.split()))
    return list(dict.fromkeys(commands))


README_COMMANDS = _readme_commands(README)


def test_the_readme_gives_commands_of_every_kind():
    modules = {c.split()[2] for c in README_COMMANDS}
    assert {"safepred.fit", "safepred.sweep", "safepred.report", "safepred.predict",
            "safepred.monitor", "safepred.collect", "safepred.controllers.sb3"} <= modules


@pytest.mark.parametrize("command", README_COMMANDS)
def test_every_command_in_the_readme_parses(command, tmp_path, capsys):
    """A README command that its own parser refuses (a required flag left out, a list
    given as a bare value) is a broken quick reference: each must get as far as
    its parser's check without an error."""
    import shlex

    if "my_car.yaml" in command:  # the README's own bring-your-own-data example
        own_data = README.split("### Bring your own data (donkeycar Tub v2)")[1]
        (tmp_path / "my_car.yaml").write_text(own_data.split("```yaml\n")[1].split("```")[0])
    argv = shlex.split(command.replace("<system>", "donkey").replace("<name>", "name")
                       .replace("my_car.yaml", str(tmp_path / "my_car.yaml")))[2:]
    module = argv.pop(0)
    if module == "safepred.fit":  # LightningCLI: keys and types checked, nothing run
        assert importlib.import_module(module).main([*argv, "--print_config"]) == 0, \
            capsys.readouterr().err
        return
    entry = importlib.import_module({"safepred.monitor": "safepred.replay"}.get(module, module))
    if module == "safepred.sweep":
        argv = entry.split_argv(argv)[0]
    entry.parser().parse_args(argv)  # required flags too (--print_config skips them)
