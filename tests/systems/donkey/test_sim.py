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


def _drive(env, steps=30, seed=2):
    frame, info = env.reset(seed=seed)
    frames, states = [], []
    for _ in range(steps):
        frames.append(frame)
        states.append(info["state"])
        frame, _, _, _, info = env.step(env.expert_action())
    return np.stack(frames), np.stack(states)


def test_a_recorded_moment_is_drawn_again_as_another_appearance_would_show_it():
    frames, states = _drive(DonkeySim(image_size=32))
    steps = np.arange(len(frames))
    env = DonkeySim(image_size=32)
    # the recorded look, from the recorded pose: the recorded frames, and under another
    # appearance what a car driven the same way under it saw (but for a few pixels at a
    # boundary: the state is recorded as float32)
    same = env.appearance_views(frames, states, list(DonkeySim.state_names), 0, steps)
    under, _ = _drive(DonkeySim(image_size=32, appearance_seed=5))
    views = env.appearance_views(frames, states, list(DonkeySim.state_names), 5, steps)
    for drawn, seen in ((same, frames), (views, under)):
        assert (drawn != seen).mean() < 1e-3
    assert np.abs(views.astype(float) - frames).mean() > 10


def test_a_tub_without_yaw_is_drawn_again_from_its_direction_of_travel():
    frames, states = _drive(DonkeySim(image_size=32))
    # a tub records positions, speed and cte, no heading (pos_z is always 0)
    tub = np.stack([states[:, 0], states[:, 1], 0 * states[:, 0], states[:, 3],
                    states[:, 4]], 1)
    names = ["pos/pos_x", "pos/pos_y", "pos/pos_z", "pos/speed", "pos/cte"]
    env = DonkeySim(image_size=32)
    views = env.appearance_views(frames, tub, names, 0, np.arange(len(frames) - 1))
    # every frame but the last (whose heading is its predecessor's) to within rounding
    assert np.abs(views.astype(float) - frames[:-1]).mean() < 1.0
    try:
        env.appearance_views(frames, tub[:, 2:], names[2:], 3, np.arange(3))
    except ValueError as exc:
        assert "position" in str(exc)
    else:
        raise AssertionError("a drive without positions was drawn")


def test_a_camera_moved_on_the_car_is_drawn_as_the_geometric_family_moves_the_view():
    """A camera turned, pitched or zoomed by ``moved_camera``'s amount moves the picture as
    the warped family does (the mount alignment finds the family's move, in pixels of the
    64-pixel frame), with the scene, not a repeated border, at its edges; no move draws
    the frame as before."""
    import pytest

    from safepred.adaptation.corruptions import corrupt
    from safepred.adaptation.mount import align, horizon
    from safepred.systems.donkey.sim import moved_camera

    sim = DonkeySim(64)
    sim.reset(seed=3)
    states = []
    for _ in range(60):
        sim.step(sim.expert_action())
        states.append(sim.state())
    states, names, steps = np.array(states), list(sim.state_names), np.arange(60)
    clean = sim.appearance_views(None, states, names, 0, steps)
    assert np.array_equal(DonkeySim(64, camera_yaw_deg=0.0, camera_roll_deg=0.0)
                          .appearance_views(None, states, names, 0, steps), clean)
    ref = clean.mean(-1).mean(0)
    for family, amount, want in (("shift", 0.08, (5.1, 0.0)), ("pitch", 0.08, (0.0, 5.1)),
                                 ("zoom", 1.15, (0.0, -1.8))):
        view = DonkeySim(64, **moved_camera(family, amount)).appearance_views(
            None, states, names, 0, steps)
        move, _ = align(ref, view.mean(-1).mean(0), pivot=horizon(ref))
        assert np.allclose(move[:2], want, atol=0.6), (family, move)
        if family == "shift":  # the turned camera sees the scene at its left edge, where
            # the warp repeats the border column
            warped = corrupt(clean, "shift", 2)
            assert np.abs(np.diff(warped[:, 40:, :4].astype(float), axis=2)).max() == 0
            assert np.abs(np.diff(view[:, 40:, :4].astype(float), axis=2)).mean() > 0.5
    rolled = DonkeySim(64, **moved_camera("roll", 5.0)).appearance_views(
        None, states, names, 0, steps)
    move, _ = align(ref, rolled.mean(-1).mean(0), pivot=horizon(ref))
    assert move[2] > 6.0  # 5 deg on the 4:3 camera look like more in the square frame
    move, _ = align(ref, rolled.mean(-1).mean(0), pivot=horizon(ref),
                    aspect=DonkeySim.camera_aspect)
    assert abs(move[2] - 5.0) < 0.5  # in the camera's own pixels, the camera's roll
    with pytest.raises(ValueError, match="no camera move"):
        moved_camera("blur", 1.0)
