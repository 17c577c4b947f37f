import numpy as np

from safepred.systems.donkey.sim import CAMERA_H, CAMERA_W, DonkeySim


def test_camera_and_observation_shapes():
    env = DonkeySim(image_size=64)
    obs, info = env.reset(seed=0)
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8
    assert env.camera_frame().shape == (CAMERA_H, CAMERA_W, 3)
    assert info["safe"] and abs(info["state"][4]) < 0.2


def test_left_lane_is_unsafe_right_lane_is_safe():
    env = DonkeySim()
    env.reset(seed=0)
    i = env._idx
    for lateral, safe in [(0.0, True), (0.3, True), (0.5, False), (0.7, False), (-0.4, False)]:
        env._pose[:2] = env.track.right_lane[i] + env.track.normals[i] * lateral
        state = env.state()
        assert np.isclose(state[4], lateral, atol=1e-4)
        assert env.is_safe(state) is safe


def test_appearance_seed_shifts_the_domain():
    a, b = DonkeySim(appearance_seed=0), DonkeySim(appearance_seed=5)
    a.reset(seed=1)
    b.reset(seed=1)
    fa, fb = a.camera_frame().astype(float), b.camera_frame().astype(float)
    assert np.abs(fa - fb).mean() > 10
    r = DonkeySim(randomize_appearance=True)
    r.reset(seed=1)
    first = r.current_appearance
    r.reset(seed=2)
    assert r.current_appearance != first


def test_expert_drives_a_lap_segment_in_lane():
    env = DonkeySim()
    env.reset(seed=3)
    safe = [env.step(env.expert_action())[4]["safe"] for _ in range(300)]
    assert all(safe)
