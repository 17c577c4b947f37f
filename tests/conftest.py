"""Shared fixtures: tiny configs and stores generated on the fly."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import pytest  # noqa: E402

from safepred.cli import build  # noqa: E402
from safepred.collection import CollectConfig, collect  # noqa: E402


def tiny_config(tmp_path, system="donkey", **overrides) -> CollectConfig:
    """A collection small enough for a unit test (a few seconds)."""
    raw = {
        "system": system,
        "root": str(tmp_path / system),
        "episodes": 3,
        "max_steps": 25,
        "image_size": 32,
        "progress": False,
        "distill": {"iterations": 1, "episodes_per_iteration": 1, "max_steps": 30, "epochs": 1},
        "controllers": [{"kind": "distilled"}, {"kind": "distilled", "noise": 0.3}],
    }
    raw.update(overrides)
    return build(CollectConfig, raw, "collect")


@pytest.fixture(scope="session")
def donkey_store(tmp_path_factory):
    """A tiny donkey collection: simulator -> Tub v2 -> decoded episode store."""
    cfg = tiny_config(tmp_path_factory.mktemp("donkey"))
    return cfg, collect(cfg)


@pytest.fixture(scope="session")
def fitted_model(tmp_path_factory):
    """One tiny Donkey fit, registered in its own MLflow store, with the monitor adapting
    its normalisation in the loop (as conf/donkey.yaml's does); ``fresh`` are drives it
    never saw (another seed), for parity and loop tests."""
    import dataclasses
    from types import SimpleNamespace

    import yaml

    import safepred
    from safepred.collection import share_controller
    from safepred.fit import run
    from tests.test_fit import TINY

    root = tmp_path_factory.mktemp("fitted")
    store = f"sqlite:///{root}/mlruns/mlflow.db"
    conf = dict(TINY, collect=dict(TINY["collect"], root=str(root / "data")),
                monitor={"adapt": "always"})
    (root / "tiny.yaml").write_text(yaml.safe_dump(conf))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", store)
        results = run(["--config", str(root / "tiny.yaml")])
        monitor = safepred.load("models:/safepred-donkey@champion")
    monitor.save(root / "monitor.pt")
    base = build(CollectConfig, conf["collect"], "collect")
    cfg = dataclasses.replace(base, root=str(root / "fresh"), seed=77, episodes=3,
                              eval_episodes=0, max_steps=40)
    share_controller(base, cfg)
    return SimpleNamespace(root=root, store=store, results=results, monitor=monitor,
                           monitor_file=root / "monitor.pt", fresh=collect(cfg))
