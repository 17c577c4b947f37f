"""Config sections are typed dataclasses built by jsonargparse: unknown keys and wrong types
are one line naming the problem, in the library and on every command line."""

from pathlib import Path

import pytest

from safepred.cli import build
from safepred.collect import config_from_args
from safepred.collection import CollectConfig
from safepred.errors import ConfigError

# imported here, not in a test: Lightning's log handler binds to the stderr of its first
# import, which must not be a test's captured one (its seed line would join the error)
from safepred.fit import main as fit_main


def test_unknown_key_names_the_closest_valid_one():
    with pytest.raises(ConfigError, match=r"collect.episods.*did you mean 'collect.episodes'"):
        build(CollectConfig, {"system": "donkey", "root": "x", "episods": 3}, "collect")


def test_nested_unknown_key_and_wrong_type():
    with pytest.raises(ConfigError, match=r"nois"):
        build(CollectConfig, {"system": "donkey", "root": "x",
                              "controllers": [{"nois": 0.1}]}, "collect")
    with pytest.raises(ConfigError, match="episodes"):
        build(CollectConfig, {"system": "donkey", "root": "x", "episodes": "many"}, "collect")


def test_unknown_system_is_rejected():
    with pytest.raises(ConfigError, match="unknown system 'tank'"):
        build(CollectConfig, {"system": "tank", "root": "x"}, "collect")


def test_nested_sections_are_built_as_dataclasses():
    cfg = build(CollectConfig, {"system": "donkey", "root": "x",
                                "controllers": [{"kind": "random", "noise": 0.1}]}, "collect")
    assert cfg.controllers[0].noise == 0.1 and cfg.distill.iterations == 3
    assert type(cfg.controllers[0]).__name__ == "ControllerConfig"


def test_dotted_overrides_and_several_configs(tmp_path):
    a = tmp_path / "a.yaml"
    b = tmp_path / "b.yaml"
    a.write_text("collect: {system: cartpole, root: r, episodes: 2}\n")
    b.write_text("collect: {max_steps: 7}\n")
    cfg = config_from_args(["--config", str(a), "--config", str(b), "--collect.episodes=5",
                            "--collect.distill.epochs", "2"])
    assert (cfg.system, cfg.episodes, cfg.max_steps, cfg.distill.epochs) == ("cartpole", 5, 7, 2)


def test_a_fit_config_serves_collect_and_typos_are_one_line(tmp_path):
    from pathlib import Path

    conf = Path(__file__).parents[1] / "conf" / "donkey.yaml"
    assert config_from_args(["--config", str(conf)]).episodes == 100
    with pytest.raises(ConfigError, match=r"collect.episdes.*did you mean 'collect.episodes'"):
        config_from_args(["--config", str(conf), "--collect.episdes=3"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("colect: {system: donkey}\n")
    with pytest.raises(ConfigError, match="colect"):
        config_from_args(["--config", str(conf), "--config", str(bad)])


def test_the_fit_keys_other_commands_read_past_are_the_fits_own(capsys, tmp_path):
    """collect reads a fit config past its other sections: the keys it ignores are the
    top-level keys of the fit's own parser (``cli.FIT_SECTIONS``, held equal to the
    parser's in test_cli), and a key
    that is not one of them is refused."""
    import yaml

    from safepred.cli import FIT_SECTIONS
    from safepred.collect import config_from_args
    from safepred.fit import run

    with pytest.raises(SystemExit):
        run(["--config", "conf/donkey.yaml", "--print_config"])
    printed = set(yaml.safe_load(capsys.readouterr().out))
    assert printed - {"config"} <= set(FIT_SECTIONS)
    assert set(FIT_SECTIONS) - printed <= {"optimizer", "lr_scheduler"}  # Lightning adds these
    assert config_from_args(["--config", "conf/donkey.yaml"]).system == "donkey"
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({**yaml.safe_load(open("conf/donkey.yaml")),
                                   "trainr": {"max_epochs": 1}}))
    with pytest.raises(ConfigError, match="trainr"):
        config_from_args(["--config", str(bad)])


def test_missing_config_file():
    with pytest.raises(ConfigError, match="nope.yaml"):
        config_from_args(["--config", "nope.yaml"])


@pytest.mark.parametrize("override, message", [
    ("--data.batch_size=0", "data.batch_size must be >= 1"),
    ("--trainer.max_epochs=-5", "trainer.max_epochs must be >= 1"),
    ("--data.splits=[0.5,0.5,0.5,0.5]", "sum to 1"),
    ("--data.stop_fraction=1.5", "data.stop_fraction"),
    ("--collect.root=/", "system folder /"),
    ("--collect.root=/etc/safepred", "inside the system folder /etc"),
    ("--monitor.alarm_horizons=[45]", "monitor.alarm_horizons [45] are not among"),
    ("--monitor.debounce=[4,2]", "monitor.debounce must be [n, m]"),
])
def test_numeric_settings_are_refused_before_any_work(override, message, tmp_path,
                                                      monkeypatch, capsys):
    """A bad setting is one line, before anything is collected (no data root appears)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlruns/mlflow.db")
    conf = Path(__file__).parents[1] / "conf" / "donkey.yaml"
    assert fit_main(["--config", str(conf), override]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and err.count("\n") == 0, err
    assert not (tmp_path / "data").exists()


CONF = Path(__file__).parents[1] / "conf"


def _within(given, read) -> bool:
    """Every value given is what was read (which adds the defaults)."""
    if isinstance(given, dict):
        return all(k in read and _within(v, read[k]) for k, v in given.items())
    if isinstance(given, list):
        return len(given) == len(read) and all(map(_within, given, read))
    return given == read


# each system's config, and each overlay (paper scale, shift) after its system's
SHIPPED = [[str(p)] for p in sorted(CONF.glob("*.yaml"))] + [
    [str(CONF / f"{p.stem.split('-')[0]}.yaml"), str(p)] for p in sorted(CONF.glob("*/*.yaml"))
    if p.parent.name != "examples"] + [  # an example's config stands alone
    [str(p)] for p in sorted(CONF.glob("examples/*.yaml"))]


@pytest.mark.parametrize("configs", SHIPPED, ids=lambda c: "+".join(Path(p).stem for p in c))
def test_every_shipped_config_is_read_by_the_fit_and_collect(configs, capsys):
    """A shipped config (an overlay after its system's) has no key the fit or collect
    refuses: a typo in one would otherwise surface only when a user runs it."""
    import yaml

    from safepred.fit import run

    args = [a for c in configs for a in ("--config", c)]
    with pytest.raises(SystemExit) as exit_:
        run([*args, "--print_config"])
    assert exit_.value.code in (0, None)
    printed = yaml.safe_load(capsys.readouterr().out)
    overlay = yaml.safe_load(open(configs[-1]))
    assert _within(overlay.get("collect") or {}, printed["collect"])  # its keys are read
    assert config_from_args(args).system == yaml.safe_load(open(configs[0]))["collect"]["system"]
