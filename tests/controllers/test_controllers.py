import numpy as np
import pytest

from safepred.controllers.base import NoisyController, RandomController
from safepred.controllers.cnn import CNNPolicy, ImagePolicyController
from safepred.controllers.distill import distill
from safepred.errors import ConfigError
from safepred.systems.cartpole import CartPole
from safepred.systems.donkey.sim import DonkeySim


def test_distilled_policy_acts_from_frames_only_and_learns(tmp_path):
    env = DonkeySim(image_size=32)
    ctrl = distill(env, iterations=2, episodes_per_iteration=1, max_steps=120, epochs=3,
                   progress=False)
    frame, _ = env.reset(seed=0)
    ctrl.reset()
    action = ctrl.act(frame)  # only a frame goes in
    assert action.shape == (2,) and env.action_space.contains(action)
    ctrl.save(tmp_path / "p.pt")
    again = ImagePolicyController.load(tmp_path / "p.pt")
    again.reset()
    assert np.allclose(again.act(frame), action, atol=1e-6)
    # the imitation is close to the expert on frames it has never seen
    errs = []
    env.reset(seed=99)
    ctrl.reset()
    for _ in range(60):
        errs.append(abs(ctrl.act(env._observe())[0] - env.expert_action()[0]))
        env.step(env.expert_action())
    assert np.mean(errs) < 0.15


def test_frame_stack_pads_with_first_frame():
    ctrl = ImagePolicyController(CNNPolicy(1, frames=3, size=16, discrete_actions=2))
    f = np.zeros((16, 16, 3), np.uint8)
    assert ctrl.stack(f).shape == (3, 16, 16, 3)
    assert ctrl.act(f)[0] in (0.0, 1.0)


def test_perturbations_respect_bounds_and_change_actions():
    low, high = np.array([-1.0, 0.0]), np.array([1.0, 1.0])
    base = RandomController(2, low=low, high=high, seed=0)
    noisy = NoisyController(base, noise=0.5, steer_bias=0.3, low=low, high=high, seed=0)
    noisy.reset(0)
    acts = np.array([noisy.act(None) for _ in range(200)])
    assert (acts >= low).all() and (acts <= high).all()
    disc = NoisyController(RandomController(1, discrete_actions=2), epsilon=1.0,
                           discrete_actions=2)
    assert {float(disc.act(None)[0]) for _ in range(50)} == {0.0, 1.0}


def test_sb3_policy_loads_as_image_controller(tmp_path, monkeypatch):
    """A trained DQN acts as a controller; training it leaves no SB3 log folder behind."""
    pytest.importorskip("stable_baselines3")
    import tempfile

    from safepred.controllers.sb3 import SB3Controller, train_policy

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where SB3 would log
    train_policy("cartpole", 80, tmp_path / "dqn.zip", size=36, buffer_size=500)
    assert not list(tmp_path.glob("SB3-*"))
    ctrl = SB3Controller(tmp_path / "dqn.zip", "dqn", size=36, frames=2)
    frame, _ = CartPole(image_size=64).reset(seed=0)
    ctrl.reset()
    assert ctrl.act(frame)[0] in (0.0, 1.0)
    with pytest.raises(ConfigError, match="expects observations"):
        SB3Controller(tmp_path / "dqn.zip", "dqn", size=64, frames=2)
    with pytest.raises(ConfigError, match="unknown SB3 algorithm"):
        SB3Controller(tmp_path / "dqn.zip", "nope")
    from safepred.systems import make_system

    pendulum = make_system("gymnasium", 36, env_id="Pendulum-v1",
                           safe="examples.pendulum.pendulum.upright")
    with pytest.raises(ConfigError, match=r"acts in Discrete\(2\), but Pendulum-v1 takes Box"):
        SB3Controller(tmp_path / "dqn.zip", "dqn", size=36, frames=2, system=pendulum)
    assert SB3Controller(tmp_path / "dqn.zip", "dqn", size=36, frames=2,
                         system=CartPole(image_size=36)).name == "sb3-dqn"


def test_train_dqn_command_saves_a_loadable_controller(tmp_path):
    from safepred.controllers.sb3 import SB3Controller
    from safepred.train_policy import main

    out = tmp_path / "dqn.zip"
    # SB3 NatureCNN needs frames of at least 36 px
    assert main(["--system", "cartpole", "--steps", "60", "--out", str(out), "--size", "36"]) == 0
    ctrl = SB3Controller(out, "dqn", size=36, frames=2)
    ctrl.reset()
    assert ctrl.act(np.zeros((64, 64, 3), np.uint8))[0] in (0.0, 1.0)


def test_an_sb3_policy_of_any_algorithm_reads_the_envs_own_observations(tmp_path,
                                                                          capsys):
    """train-policy on a config's gymnasium env and its observation vectors (A2C), then
    the same policy collects episodes as ``kind: sb3, observation: env``; a policy for
    another observation space and an algorithm the actions do not fit are one error."""
    pytest.importorskip("stable_baselines3")
    from safepred.cli import build
    from safepred.collection import CollectConfig, collect
    from safepred.controllers.sb3 import SB3Controller
    from safepred.systems import make_system
    from safepred.train_policy import main

    out = tmp_path / "policies" / "a2c"
    assert main(["--config", "conf/examples/pendulum.yaml", "--algo", "a2c",
                 "--observation", "env", "--steps", "40", "--size", "16",
                 "--out", str(out)]) == 0
    assert out.is_file() and not list(out.parent.glob(".tmp-*"))
    kwargs = {"env_id": "Pendulum-v1", "safe": "examples.pendulum.pendulum.upright",
              "state": "examples.pendulum.pendulum.state"}
    pendulum = make_system("gymnasium", 16, **kwargs)
    ctrl = SB3Controller(out, "a2c", observation="env", system=pendulum)
    pendulum.reset(seed=1)
    action = ctrl.act(np.zeros((16, 16, 3), np.uint8))  # the frame is not what it reads
    assert action.shape == (1,) and pendulum.action_space.contains(action)
    assert ctrl.name == "sb3-a2c-env"
    with pytest.raises(ConfigError, match="expects observations .* gives"):
        SB3Controller(out, "a2c", observation="env", system=CartPole(image_size=16))
    with pytest.raises(ConfigError, match="needs the system it drives"):
        SB3Controller(out, "a2c", observation="env")
    capsys.readouterr()
    assert main(["--config", "conf/examples/pendulum.yaml", "--algo", "dqn",
                 "--observation", "env", "--steps", "10", "--out", str(tmp_path / "d")]) != 0
    said = capsys.readouterr().err.strip().splitlines()
    assert len(said) == 1 and "SB3 DQN cannot train on Pendulum-v1's Box" in said[0]
    assert not (tmp_path / "d").exists()
    raw = {"system": "gymnasium", "system_kwargs": kwargs, "root": str(tmp_path / "data"),
           "episodes": 2, "max_steps": 10, "image_size": 16, "progress": False,
           "controllers": [{"kind": "sb3", "algo": "a2c", "observation": "env",
                            "path": str(out), "noise": 0.2}]}
    store = collect(build(CollectConfig, raw, "collect"))
    metas = [store.load(n).meta for n in store.names()]
    assert {m["controller"].split("+")[0] for m in metas} == {"sb3-a2c-env"}
    with pytest.raises(ConfigError, match="observation='env' is for kind sb3"):
        build(CollectConfig, dict(raw, controllers=[{"kind": "random", "observation": "env"}]),
              "collect")
