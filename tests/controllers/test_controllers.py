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

    from safepred.controllers.sb3 import SB3Controller, train_dqn

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where SB3 would log
    train_dqn("cartpole", 80, tmp_path / "dqn.zip", size=36, buffer_size=500)
    assert not list(tmp_path.glob("SB3-*"))
    ctrl = SB3Controller(tmp_path / "dqn.zip", "dqn", size=36, frames=2)
    frame, _ = CartPole(image_size=64).reset(seed=0)
    ctrl.reset()
    assert ctrl.act(frame)[0] in (0.0, 1.0)
    with pytest.raises(ConfigError, match="expects observations"):
        SB3Controller(tmp_path / "dqn.zip", "dqn", size=64, frames=2)
    with pytest.raises(ConfigError, match="unknown SB3 algorithm"):
        SB3Controller(tmp_path / "dqn.zip", "nope")


def test_train_dqn_command_saves_a_loadable_controller(tmp_path):
    from safepred.controllers.sb3 import SB3Controller, main

    out = tmp_path / "dqn.zip"
    # SB3 NatureCNN needs frames of at least 36 px
    assert main(["--system", "cartpole", "--steps", "60", "--out", str(out), "--size", "36"]) == 0
    ctrl = SB3Controller(out, "dqn", size=36, frames=2)
    ctrl.reset()
    assert ctrl.act(np.zeros((64, 64, 3), np.uint8))[0] in (0.0, 1.0)
