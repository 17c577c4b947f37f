import pytest

from safepred.collect import CollectConfig, config_from_args
from safepred.config import from_dict
from safepred.errors import ConfigError


def test_unknown_key_names_the_closest_valid_one():
    with pytest.raises(ConfigError, match=r"collect.episods.*did you mean 'episodes'"):
        from_dict(CollectConfig, {"system": "donkey", "root": "x", "episods": 3}, "collect")


def test_nested_unknown_key_and_wrong_type():
    with pytest.raises(ConfigError, match=r"collect.controllers\[0\].nois"):
        from_dict(CollectConfig, {"system": "donkey", "root": "x",
                                  "controllers": [{"nois": 0.1}]}, "collect")
    with pytest.raises(ConfigError, match="collect.episodes must be int"):
        from_dict(CollectConfig, {"system": "donkey", "root": "x", "episodes": "many"},
                  "collect")


def test_unknown_system_is_rejected():
    with pytest.raises(ConfigError, match="unknown system 'tank'"):
        from_dict(CollectConfig, {"system": "tank", "root": "x"}, "collect")


def test_dotted_overrides_and_several_configs(tmp_path):
    a = tmp_path / "a.yaml"
    b = tmp_path / "b.yaml"
    a.write_text("collect: {system: cartpole, root: r, episodes: 2}\n")
    b.write_text("collect: {max_steps: 7}\n")
    cfg = config_from_args(["--config", str(a), "--config", str(b), "--collect.episodes=5",
                            "--collect.distill.epochs", "2"])
    assert (cfg.system, cfg.episodes, cfg.max_steps, cfg.distill.epochs) == ("cartpole", 5, 7, 2)


def test_missing_config_file():
    with pytest.raises(ConfigError, match="does not exist"):
        config_from_args(["--config", "nope.yaml"])
