"""Every entry point follows one convention (jsonargparse): --help lists the settings and
exits 0, --print_config prints them, a typo is one line naming the closest key."""

import importlib
from pathlib import Path

import pytest

COMMANDS = {"safepred.collect": ["--collect.episodes", "--collect.tubs"],
            "safepred.predict": ["--model", "--tub", "--label.key", "--label.csv"],
            "safepred.report": ["--experiment", "--metric", "--sort", "--all"],
            "safepred.train_policy": ["--system", "--algo", "--observation", "--steps", "--out"]}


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


ROOT = Path(__file__).parents[1]
#: the user's guide: the README and every page under docs/
GUIDE = {p.relative_to(ROOT).as_posix(): p.read_text()
         for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")),
                   *sorted((ROOT / "docs" / "results").glob("*.md"))]}
OWN_DATA = "### Bring your own data (donkeycar Tub v2)"


def _readme_commands(text: str) -> list[str]:
    """Every ``python -m safepred.*`` or ``safepred <command>`` command a page gives, in
    a code block (a line, with its ``\\`` continuations) or inline in the prose (with
    arguments), as ``python -m safepred.<module> ...``."""
    import re

    from safepred.__main__ import COMMANDS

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

    def canonical(line: str) -> str | None:
        words = line.split()
        if line.startswith("python -m safepred."):
            return line
        if len(words) > 2 and words[0] == "safepred" and words[1] in COMMANDS:
            return " ".join(["python -m", COMMANDS[words[1]][0], *words[2:]])
        return None

    commands = []
    for block in blocks:
        for line in block.replace("\\\n", " ").splitlines():
            line = canonical(line.strip().removeprefix("$ ").split(" #")[0].strip())
            if line:
                commands.append(line)
    for span in re.findall(r"`((?:python -m )?safepred[ .][^`]*)`", "\n".join(prose)):
        if len(span.split()) > 3:  # a bare `python -m safepred.replay` names it, runs nothing
            line = canonical(" ".join(span.split()))
            if line:
                commands.append(line)
    return list(dict.fromkeys(commands))


GUIDE_COMMANDS = [(page, c) for page, text in GUIDE.items() for c in _readme_commands(text)]


def test_the_guide_gives_commands_of_every_kind():
    modules = {c.split()[2] for _, c in GUIDE_COMMANDS}
    assert {"safepred.fit", "safepred.sweep", "safepred.report", "safepred.predict",
            "safepred.replay", "safepred.collect", "safepred.train_policy"} <= modules
    assert not any("safepred.monitor" in c for _, c in GUIDE_COMMANDS)  # no entry point


def test_the_readme_is_a_guide_not_a_notebook():
    readme = GUIDE["README.md"]
    assert len(readme.splitlines()) <= 220
    assert "make run" in readme and "make test" in readme
    for page in ("docs/user-guide.md", "docs/method.md", "docs/results/README.md",
                 "docs/development.md"):
        assert page in GUIDE and f"({page})" in readme, page


def test_results_are_short_files_whose_links_resolve():
    """docs/results/ holds one short file per experiment; every relative link from a
    page of the guide to a file (and a heading in it) resolves."""
    import re

    results = [p for p in GUIDE if p.startswith("docs/results/")]
    assert len(results) > 5
    for page in results:
        assert len(GUIDE[page].splitlines()) <= 400, page

    def anchors(text: str) -> set[str]:
        heads = re.findall(r"^#+ (.+)$", text, flags=re.M)
        return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in heads}

    for page, text in GUIDE.items():
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            path, _, anchor = target.partition("#")
            file = (ROOT / page).parent / path
            assert file.exists(), f"{page} links {target}"
            if anchor and file.suffix == ".md":
                assert anchor in anchors(file.read_text()), f"{page} links {target}"


@pytest.mark.parametrize("page, command", GUIDE_COMMANDS)
def test_every_command_in_the_guide_parses(page, command, tmp_path, capsys):
    """A command of the guide that its own parser refuses (a required flag left out, a
    list given as a bare value) is a broken quick reference: each must get as far as its
    parser's check without an error."""
    import shlex

    if "my_car.yaml" in command:  # the guide's own bring-your-own-data example
        own = next(t for t in GUIDE.values() if OWN_DATA in t).split(OWN_DATA)[1]
        (tmp_path / "my_car.yaml").write_text(own.split("```yaml\n")[1].split("```")[0])
    argv = shlex.split(command.replace("<system>", "donkey").replace("<name>", "name")
                       .replace("my_car.yaml", str(tmp_path / "my_car.yaml")))[2:]
    module = argv.pop(0)
    if module == "safepred.fit":  # LightningCLI: keys and types checked, nothing run
        assert importlib.import_module(module).main([*argv, "--print_config"]) == 0, \
            capsys.readouterr().err
        return
    if module == "safepred.sweep":
        from safepred.sweep import parse_sweep

        parse_sweep(argv)
        return
    importlib.import_module(module).parser().parse_args(argv)  # required flags too


def test_one_console_script_runs_every_command(capsys):
    """``safepred <command>`` is ``python -m <module>``: the same parser and help."""
    from safepred.__main__ import COMMANDS, main

    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in COMMANDS)
    for name, (module, _) in COMMANDS.items():
        assert main([name, "--help"]) == 0, name
        assert f"usage: python -m {module}" in capsys.readouterr().out
    assert main(["replya"]) == 2
    assert "did you mean 'replay'" in capsys.readouterr().err
    assert main([]) == 2


@pytest.mark.slow
def test_python_dash_m_runs_every_command():
    """``python -m safepred.<module> --help`` (what the guide gives) runs the command: a
    module without a ``__main__`` block would exit 0 having done nothing."""
    import subprocess
    import sys

    from safepred.__main__ import COMMANDS

    for name, (module, _) in COMMANDS.items():
        proc = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True,
                              text=True, timeout=120)
        assert proc.returncode == 0, (name, proc.stderr[-500:])
        assert f"usage: python -m {module}" in proc.stdout, name


def test_the_sections_other_commands_read_past_are_the_fits():
    """``cli`` imports no command: its list of the fit config's sections is the fit's own."""
    from safepred.cli import FIT_SECTIONS
    from safepred.fit import parser

    sections = {a.dest.split(".")[0] for a in parser()._actions
                if a.dest not in ("help", "config", "print_config")}
    assert set(FIT_SECTIONS) == sections
