import numpy as np

from safepred.systems.carracing import CarRacing, points_in_quads


def test_points_in_quads_either_winding():
    square = np.array([[[0, 0], [1, 0], [1, 1], [0, 1]]], float)
    assert points_in_quads(np.array([0.5, 0.5]), square)[0]
    assert points_in_quads(np.array([0.5, 0.5]), square[:, ::-1])[0]
    assert not points_in_quads(np.array([1.5, 0.5]), square)[0]


def test_on_track_at_start_off_road_is_unsafe_but_not_terminal():
    env = CarRacing(image_size=64)
    frame, info = env.reset(seed=3)
    assert frame.shape == (64, 64, 3)
    assert env.env.t >= 1.0  # the zoom-in frames were skipped
    assert info["safe"]
    x, y = env.env.track[0][2:4]
    env.env.car.hull.position = (x + 40.0, y + 40.0)  # on grass, well inside the playfield
    _, _, terminated, _, info = env.step(np.zeros(3))
    assert not info["safe"] and not terminated


def test_expert_stays_on_road():
    env = CarRacing()
    env.reset(seed=4)
    safe = [env.step(env.expert_action())[4]["safe"] for _ in range(150)]
    assert np.mean(safe) > 0.95


def test_randomized_appearance_changes_colours():
    plain, shifted = CarRacing(image_size=32), CarRacing(image_size=32, randomize_appearance=True)
    f0, _ = plain.reset(seed=1)
    f1, _ = shifted.reset(seed=1)
    assert np.abs(f0.astype(int).mean((0, 1)) - f1.astype(int).mean((0, 1))).max() > 10
    plain.close()
    shifted.close()
