"""A robot none of the package knows: gymnasium's Pendulum through ``GymnasiumSystem``, a
hand-written ``System`` subclass, and a controller, all named by class path in one config
and defined here, outside ``safepred/``; each fits a tiny pipeline."""

import gymnasium as gym
import numpy as np
import pytest
import yaml

from safepred.cli import build
from safepred.collection import CollectConfig, collect
from safepred.errors import ConfigError
from safepred.systems import GymnasiumSystem, make_system
from safepred.systems.base import System

HERE = __name__


# ------------------------------------------------------------------ the user's side


def upright(env, obs, info) -> bool:
    """Pendulum is safe while it stays in the upper half (cos theta > 0)."""
    return bool(obs[0] > 0.0)


def angle_state(env, obs, info) -> np.ndarray:
    theta = float(np.arctan2(obs[1], obs[0]))
    return np.array([theta, float(obs[2])], np.float32)


def swing_expert(env, obs, info) -> np.ndarray:
    """A PD law towards upright (privileged: it reads the state)."""
    theta = float(np.arctan2(obs[1], obs[0]))
    return np.array([np.clip(-6.0 * theta - 1.0 * obs[2], -2.0, 2.0)], np.float32)


def not_a_bool(env, obs, info):
    return 0.7


def jitter(frame: np.ndarray) -> np.ndarray:
    """A controller that is a plain function of the frame: torque from its brightness."""
    return np.array([np.sin(float(frame.mean()))], np.float32)


class Hover(System):
    """A hand-written system: a point that drifts up and down; safe while |y| <= 1. The
    frame is a bright bar at its height."""

    state_names = ("y", "v")
    action_dim = 1

    def __init__(self, image_size: int = 32, drift: float = 0.15) -> None:
        super().__init__(image_size)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.drift, self.y, self.v = drift, 0.0, 0.0
        self.rng = np.random.default_rng(0)

    def _frame(self) -> np.ndarray:
        frame = np.full((self.image_size, self.image_size, 3), 30, np.uint8)
        row = int(np.clip((1.5 - self.y) / 3.0 * self.image_size, 0, self.image_size - 2))
        frame[row:row + 2] = 220
        return frame

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.rng = np.random.default_rng(seed)
        self.y, self.v = float(self.rng.uniform(-0.5, 0.5)), 0.0
        return self._frame(), self.info()

    def step(self, action):
        self.v += 0.1 * float(np.asarray(action).reshape(-1)[0]) + \
            self.drift * float(self.rng.normal())
        self.y += 0.1 * self.v
        terminated = abs(self.y) > 1.5
        return self._frame(), 0.0, terminated, False, self.info()

    def state(self) -> np.ndarray:
        return np.array([self.y, self.v], np.float32)

    def is_safe(self, state: np.ndarray) -> bool:
        return abs(float(state[0])) <= 1.0

    def expert_action(self) -> np.ndarray:
        return np.array([np.clip(-2.0 * self.y - self.v, -1, 1)], np.float32)


class Hold(gym.Env):
    """An env that does not render (for the error)."""

    metadata = {"render_modes": ["rgb_array"]}
    action_space = gym.spaces.Discrete(2)
    observation_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    def __init__(self, render_mode=None):
        self.render_mode = render_mode

    def reset(self, *, seed=None, options=None):
        return np.zeros(1, np.float32), {}

    def render(self):
        return None


class Juggle(Hold):
    """An env whose action space is not one a controller here can drive."""

    action_space = gym.spaces.MultiDiscrete([2, 3])

    def render(self):
        return np.zeros((8, 8, 3), np.uint8)


class Offset(Hold):
    """Actions -1, 0, 1 (``Discrete(3, start=-1)``) and an observation that is a dict."""

    action_space = gym.spaces.Discrete(3, start=-1)
    observation_space = gym.spaces.Dict({"x": gym.spaces.Box(-1, 1, (1,), np.float32)})

    def reset(self, *, seed=None, options=None):
        self.seen = []
        return {"x": np.zeros(1, np.float32)}, {}

    def step(self, action):
        assert action in (-1, 0, 1), action
        self.seen.append(action)
        return {"x": np.zeros(1, np.float32)}, 0.0, False, False, {}

    def render(self):
        return np.full((8, 8, 3), 90, np.uint8)


def obs_x(env, obs, info):
    return np.asarray(obs["x"], np.float32)


def always(env, obs, info) -> bool:
    return True


gym.register("safepred-test/Hold-v0", entry_point=f"{HERE}:Hold")
gym.register("safepred-test/Offset-v0", entry_point=f"{HERE}:Offset")
gym.register("safepred-test/Juggle-v0", entry_point=f"{HERE}:Juggle")

PENDULUM = {"env_id": "Pendulum-v1", "safe": f"{HERE}.upright", "state": f"{HERE}.angle_state",
            "expert": f"{HERE}.swing_expert", "state_names": ["theta", "theta_dot"]}


# ------------------------------------------------------------------ tests


def test_a_registered_env_becomes_a_system_with_its_predicate_state_and_expert():
    system = make_system("gymnasium", 32, **PENDULUM)
    frame, info = system.reset(seed=3)
    assert frame.shape == (32, 32, 3) and frame.dtype == np.uint8
    assert info["state"].shape == (2,) and isinstance(info["safe"], bool)
    assert system.action_dim == 1 and system.discrete_actions == 0
    assert system.state_names == ("theta", "theta_dot")
    frame2, _, terminated, truncated, info2 = system.step(system.expert_action())
    assert not terminated and frame2.shape == frame.shape
    assert info2["safe"] == (np.cos(info2["state"][0]) > 0)
    same = make_system("safepred.systems.GymnasiumSystem", 32, **PENDULUM)
    assert isinstance(same, GymnasiumSystem)
    assert not system.ground_camera  # a pendulum seen from the side
    assert make_system("gymnasium", 32, **PENDULUM, ground_camera=True).ground_camera


@pytest.mark.parametrize("kwargs, says", [
    ({"env_id": "safepred-test/Hold-v0", "safe": f"{HERE}.upright"},
     "does not render RGB frames"),
    ({"env_id": "safepred-test/Juggle-v0", "safe": f"{HERE}.upright"},
     "is not supported: a Discrete one or a bounded 1-D Box"),
    (dict(PENDULUM, crop=[0, 10]), r"crop is \[top, bottom, left, right\]"),
    ({"env_id": "safepred-test/Offset-v0", "safe": f"{HERE}.upright"},
     "not a flat vector, so it cannot be the true state"),
    (dict(PENDULUM, safe=f"{HERE}.not_a_bool"), "must return a bool, got float"),
    (dict(PENDULUM, safe=f"{HERE}.nowhere"), "does not import"),
    ({"env_id": "NoSuchEnv-v9", "safe": f"{HERE}.upright"}, "gymnasium cannot make"),
    ({"safe": f"{HERE}.upright"}, "needs system_kwargs.env_id"),
])
def test_a_system_that_cannot_serve_is_refused_before_any_episode_is_written(kwargs, says,
                                                                          tmp_path):
    raw = {"system": "gymnasium", "system_kwargs": kwargs, "root": str(tmp_path / "d"),
           "episodes": 2, "max_steps": 5, "image_size": 32, "progress": False,
           "controllers": [{"kind": "random"}]}
    with pytest.raises(ConfigError, match=says):
        collect(build(CollectConfig, raw, "collect"))
    assert not list(tmp_path.rglob("*.npy"))


def test_a_discrete_space_that_does_not_start_at_zero_gets_its_own_actions():
    system = make_system("gymnasium", 16, env_id="safepred-test/Offset-v0",
                         safe=f"{HERE}.always", state=f"{HERE}.obs_x")
    assert system.discrete_actions == 3
    for a in (0, 1, 2):  # stored 0..n-1, sent as -1, 0, 1
        system.step(np.array([a], np.float32))
    assert system.env.unwrapped.seen == [-1, 0, 1]


def test_runs_of_each_gymnasium_env_are_named_after_it(tmp_path):
    raw = {"system": "gymnasium", "system_kwargs": PENDULUM, "root": str(tmp_path / "p"),
           "episodes": 1, "max_steps": 3, "image_size": 32, "progress": False,
           "controllers": [{"kind": "random"}]}
    store = collect(build(CollectConfig, raw, "collect"))
    assert store.manifest["name"] == "gymnasium-Pendulum-v1"
    assert store.manifest["system"] == "gymnasium"


def test_systems_and_controllers_of_ones_own_by_class_path(tmp_path):
    """A System subclass and a function controller from this file, no package file
    touched; the perturbations apply to them; a bad path is one clear error."""
    raw = {"system": f"{HERE}.Hover", "root": str(tmp_path / "hover"), "episodes": 3,
           "max_steps": 20, "image_size": 32, "progress": False,
           "controllers": [{"kind": f"{HERE}.jitter", "noise": 0.3},
                           {"kind": "distilled"}],
           "distill": {"iterations": 1, "episodes_per_iteration": 1, "max_steps": 20,
                       "epochs": 1}}
    store = collect(build(CollectConfig, raw, "collect"))
    metas = [store.load(n).meta for n in store.names()]
    assert {m["controller"].split("+")[0] for m in metas} >= {"jitter"}
    assert store.manifest["system"] == f"{HERE}.Hover"
    with pytest.raises(ConfigError, match="neither one of .* nor the dotted path"):
        build(CollectConfig, dict(raw, controllers=[{"kind": "bogus"}]), "collect")
    # refused in the config, before any episode: a path that does not import, options
    # for a built-in, a randomized look the system does not have, a bad keyword
    with pytest.raises(ConfigError, match="controller .*nowhere.* does not import"):
        build(CollectConfig, dict(raw, controllers=[{"kind": f"{HERE}.nowhere"}]), "collect")
    with pytest.raises(ConfigError, match="options are for a controller of your own"):
        build(CollectConfig, dict(raw, controllers=[{"kind": "random", "options": {"a": 1}}]),
              "collect")
    with pytest.raises(ConfigError, match="collect.randomized needs a system with"):
        build(CollectConfig, dict(raw, randomized=0.5), "collect")
    with pytest.raises(ConfigError, match="bad system_kwargs for .*Hover.*wind"):
        collect(build(CollectConfig, dict(raw, root=str(tmp_path / "x"),
                                          system_kwargs={"wind": 2}), "collect"))
    assert not (tmp_path / "x").exists() or not list((tmp_path / "x").rglob("*.npy"))
    spelled = build(CollectConfig, dict(raw, system="safepred.systems.cartpole.CartPole"),
                    "collect")
    assert spelled.system == "cartpole"  # one spelling, one provenance
    with pytest.raises(ConfigError, match="does not import"):
        build(CollectConfig, dict(raw, system=f"{HERE}.Nowhere"), "collect")
    with pytest.raises(ConfigError, match="is not a subclass of"):
        build(CollectConfig, dict(raw, system=f"{HERE}.Hold"), "collect")


@pytest.mark.parametrize("system", ["gymnasium", "hover"])
def test_a_tiny_pipeline_fits_on_a_system_none_of_the_package_names(system, tmp_path,
                                                                    monkeypatch):
    from safepred.fit import run
    from tests.test_fit import TINY

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlruns/mlflow.db")
    own = {"system": "gymnasium", "system_kwargs": PENDULUM, "max_steps": 40,
           "eval_max_steps": 40,
           "controllers": [{"kind": "distilled"}, {"kind": "random", "noise": 0.5}]} \
        if system == "gymnasium" else \
        {"system": f"{HERE}.Hover", "controllers": [{"kind": "distilled", "noise": 0.5},
                                                   {"kind": f"{HERE}.jitter"}]}
    conf = dict(TINY, collect=dict(TINY["collect"], root=str(tmp_path / "data"), **own),
                calibration={"names": ["logistic",
                                       "tests.calibration.test_calibrators.Cube"]})
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(conf))
    results = run(["--config", str(tmp_path / "c.yaml")])
    for k in (3, 6):
        assert 0 <= results[f"test/f1_k{k}"] <= 1
        assert f"conformal/valid/coverage_k{k}" in results
    assert results["model_uri"].startswith("models:/safepred-")


def test_the_pendulum_example_fits_tiny_from_its_own_config(tmp_path, monkeypatch):
    """conf/examples/pendulum.yaml as shipped (its callables in examples/, outside the
    package), cut to a tiny run."""
    from safepred.fit import run

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlruns/mlflow.db")
    results = run(["--config", "conf/examples/pendulum.yaml",
                   f"--collect.root={tmp_path / 'data'}", "--collect.episodes=4",
                   "--collect.eval_episodes=9", "--collect.max_steps=40",
                   "--collect.eval_max_steps=40", "--collect.image_size=32",
                   "--collect.num_envs=1", "--collect.progress=false",
                   "--collect.distill.iterations=1", "--collect.distill.max_steps=30",
                   "--collect.distill.epochs=1", "--data.horizons=[3, 6]", "--data.window=2",
                   "--trainer.max_epochs=1", "--stage_max_epochs={encoder: 1}",
                   "--trainer.enable_progress_bar=false"])
    assert 0 <= results["test/f1_k6"] <= 1 and "oracle/auroc_k6" in results
    assert results["model_uri"] == "models:/safepred-gymnasium-Pendulum-v1@challenger"
