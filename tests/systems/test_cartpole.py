import math

import numpy as np

from safepred.systems.cartpole import CartPole


def test_frames_state_and_safety_threshold():
    env = CartPole(image_size=48)
    frame, info = env.reset(seed=0)
    assert frame.shape == (48, 48, 3) and frame.dtype == np.uint8
    assert info["state"].shape == (4,) and info["safe"]
    s = info["state"].copy()
    s[2] = math.radians(5.9)
    assert env.is_safe(s)
    s[2] = math.radians(6.1)
    assert not env.is_safe(s)


def test_episode_runs_past_twelve_degrees_so_unsafe_frames_exist():
    env = CartPole()
    env.reset(seed=1)
    env.env.state = np.array([0.0, 0.0, math.radians(20), 0.0])
    _, _, terminated, _, info = env.step(1)
    assert not terminated and not info["safe"]


def test_expert_balances():
    env = CartPole()
    env.reset(seed=2)
    for _ in range(200):
        _, _, terminated, _, info = env.step(env.expert_action())
        assert info["safe"] and not terminated


def test_randomized_appearance_shifts_frames_not_dynamics():
    plain, shifted = CartPole(image_size=32), CartPole(image_size=32, randomize_appearance=True)
    f0, _ = plain.reset(seed=3)
    f1, _ = shifted.reset(seed=3)
    assert f0.shape == f1.shape and f1.dtype == np.uint8
    assert np.abs(f0.astype(int) - f1.astype(int)).mean() > 10
    np.testing.assert_array_equal(plain.state(), shifted.state())


def test_a_recorded_frame_under_another_appearance_is_what_that_appearance_shows():
    plain, shifted = CartPole(image_size=32), CartPole(image_size=32, randomize_appearance=True)
    frames, under = [plain.reset(seed=4)[0]], [shifted.reset(seed=4)[0]]
    for a in (1, 0, 1, 1, 0):
        frames.append(plain.step(a)[0])
        under.append(shifted.step(a)[0])
    frames, under = np.stack(frames), np.stack(under)
    views = plain.appearance_views(frames, np.zeros((6, 4)), list(CartPole.state_names), 4,
                                   np.arange(6))
    np.testing.assert_array_equal(views, under)
    assert not np.array_equal(views, frames)
