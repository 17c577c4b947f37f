"""Every entry point follows one convention (jsonargparse): --help lists the settings and
exits 0, --print_config prints them, a typo is one line naming the closest key."""

import importlib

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
