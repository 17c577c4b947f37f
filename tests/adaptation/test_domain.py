import numpy as np
import pytest

from safepred.adaptation.corruptions import TUNING, corrupt
from safepred.adaptation.domain import InputDomain, sharpness


@pytest.fixture(scope="module")
def cartpole_frames():
    """Frames of a real CartPole episode (64x64, random actions): train frames and, from
    another seed, fresh ones."""
    from safepred.systems.cartpole import CartPole

    def episode(seed: int) -> np.ndarray:
        env, rng = CartPole(image_size=64), np.random.default_rng(seed)
        frames = [env.reset(seed=seed)[0]]
        for _ in range(60):
            frame, _, terminated, truncated, _ = env.step(int(rng.integers(2)))
            frames.append(frame)
            if terminated or truncated:
                break
        env.close()
        return np.stack(frames)

    return np.concatenate([episode(0), episode(1)]), episode(2)


def _gray(frames: np.ndarray) -> np.ndarray:
    return frames.mean(-1)


def test_sharpness_falls_with_blur_and_ignores_exposure_and_contrast(cartpole_frames):
    """A box blur of radius r takes sharpness down step by step; an affine change of the
    frame (darker, brighter, lower contrast, hazier) leaves it, and noise raises it."""
    _, fresh = cartpole_frames
    clean = sharpness(_gray(fresh))
    blurred = [sharpness(_gray(corrupt(fresh, "blur", s))) for s in (1, 2, 3)]
    assert (clean > blurred[0]).all() and (blurred[0] > blurred[1]).all()
    assert (blurred[1] > blurred[2]).all()
    for family in ("dark", "bright", "contrast", "haze"):
        # rounding to grey levels moves it a little, never as far as the mildest blur
        assert np.abs(sharpness(_gray(corrupt(fresh, family, 2))) - clean).max() < \
            0.25 * (clean - blurred[0]).min()
    assert (sharpness(_gray(corrupt(fresh, "noise", 1, seed=3))) > clean - 0.01).all()
    # a blur across the frame only (a camera moving sideways) lowers that direction's
    # and leaves the other; pooled over both directions it hardly shows
    motion = sharpness(_gray(corrupt(fresh, "motion", 1)))
    assert (motion[:, 1] < clean[:, 1] - 0.05).all()
    assert np.abs(motion[:, 0] - clean[:, 0]).max() < 0.02
    assert (sharpness(_gray(corrupt(fresh, "motion", 1)), per_direction=False) >
            sharpness(_gray(fresh), per_direction=False) - 0.05).all()
    # a frame with edges across it only has no sharpness down it
    stripes = np.tile(np.arange(16.0) % 2, (1, 16, 1))
    s = sharpness(stripes)
    assert s.shape == (1, 2) and np.isnan(s[0, 0])
    assert s[0, 1] == pytest.approx(sharpness(stripes, per_direction=False)[0, 0])
    assert np.isnan(sharpness(np.zeros((1, 8, 8)))).all()  # a flat frame has no edge
    with pytest.raises(ValueError, match="grey frames must be"):
        sharpness(np.zeros((8, 8)))


def test_frames_blurrier_than_any_training_frame_are_outside_the_domain(cartpole_frames):
    """Fitted on real training frames, the domain keeps fresh clean frames and those of
    every photometric family (exposure, contrast, noise, haze at every severity) and rejects
    the blurred ones, along both directions or sideways only, at every radius (CartPole's
    frames are all equally sharp); a domain fitted without sharpness (a model saved before
    it) judges no frame by its blur, one saved before the direction counted pools both
    directions, and the fitted bound survives a state round trip."""
    train, fresh = cartpole_frames
    a = np.zeros((len(train), 1))
    d = InputDomain().fit(a, _gray(train).mean((1, 2)) / 255, sharpnesses=sharpness(_gray(train)))
    assert np.isfinite(d.sharpness_low).all() and d.per_direction

    def outside(frames: np.ndarray, domain: InputDomain = d) -> np.ndarray:
        g = _gray(frames) / 255
        return domain.outside(g.mean((1, 2)), np.zeros((len(g), 1)), adapted=True,
                              sharpnesses=domain.frame_sharpness(g))

    assert not outside(fresh).any()
    for family in (f for f in TUNING if f not in ("blur", "motion")):
        for s in (1, 2, 3):
            assert not outside(corrupt(fresh, family, s, seed=1)).any(), (family, s)
    for s in (1, 2, 3):
        assert outside(corrupt(fresh, "blur", s)).all(), s
        assert outside(corrupt(fresh, "motion", s)).all(), s
    again = InputDomain.from_state(d.state())
    assert np.array_equal(again.sharpness_low, d.sharpness_low) and again.per_direction
    assert outside(corrupt(fresh, "blur", 3), again).all()
    pooled = InputDomain().fit(a, _gray(train).mean((1, 2)) / 255,
                               sharpnesses=sharpness(_gray(train), per_direction=False))
    state = pooled.state()  # as a model saved before the directions were judged apart
    assert isinstance(state["sharpness_low"], float)
    pooled = InputDomain.from_state(state)
    assert not pooled.per_direction and not outside(fresh, pooled).any()
    assert outside(corrupt(fresh, "blur", 1), pooled).all()
    assert not outside(corrupt(fresh, "motion", 1), pooled).any()  # what it missed
    old = {k: v for k, v in d.state().items()  # a model saved before sharpness
           if k in ("margin", "action_low", "action_high", "intensity")}
    assert not outside(corrupt(fresh, "blur", 3), InputDomain.from_state(old)).any()
    unfitted = InputDomain().fit(a, _gray(train).mean((1, 2)) / 255)
    assert unfitted.state()["sharpness_low"] is None
    assert not outside(corrupt(fresh, "blur", 3), unfitted).any()


def test_a_blur_is_tolerated_only_within_every_horizons_tolerance():
    """``tolerates`` admits a blur when, at every horizon, AUROC falls by at most 0.03,
    ECE stays at most 0.05 and the alarm's FPR rises by at most 0.05; an undefined AUROC
    (one class) decides nothing."""
    from safepred.adaptation.domain import tolerates

    sharp = [{"auroc": 0.90, "ece": 0.02, "fpr": 0.10}] * 2
    ok = {"auroc": 0.88, "ece": 0.05, "fpr": 0.15}
    assert tolerates(sharp, [ok, ok])
    for worse in ({"auroc": 0.86}, {"ece": 0.06}, {"fpr": 0.16}):
        assert not tolerates(sharp, [ok, {**ok, **worse}]), worse
    assert tolerates(sharp, [ok, {**ok, "auroc": float("nan")}])


def test_admitting_a_blur_lowers_the_bound_to_the_blurred_frames(cartpole_frames):
    """Admitting blur-1 keeps those frames inside and blur-3 still outside; the admitted
    severity survives the state; an adapting monitor's bound is admitted apart; a domain
    without a sharpness bound admits nothing."""
    train, fresh = cartpole_frames
    g = _gray(train) / 255
    d = InputDomain().fit(np.zeros((len(g), 1)), g.mean((1, 2)), sharpnesses=sharpness(g))
    d.admit_blur(1, sharpness(_gray(corrupt(train, "blur", 1))))
    for s, out in ((1, False), (3, True)):
        f = _gray(corrupt(fresh, "blur", s)) / 255
        assert (d.outside(f.mean((1, 2)), np.zeros((len(f), 1)), sharpnesses=sharpness(f))
                == out).all(), s
    assert InputDomain.from_state(d.state()).blur_admitted == 1
    # a sideways blur of the admitted radius is admitted with it, a wider one is not
    for s, out in ((1, False), (3, True)):
        f = _gray(corrupt(fresh, "motion", s)) / 255
        assert (d.outside(f.mean((1, 2)), np.zeros((len(f), 1)), sharpnesses=sharpness(f))
                == out).all(), s
    # a monitor adapting its normalisation has its own bound, admitted on its own
    f = _gray(corrupt(fresh, "blur", 3)) / 255
    args = f.mean((1, 2)), np.zeros((len(f), 1))
    assert d.outside(*args, adapted=True, sharpnesses=sharpness(f)).all()
    d.admit_blur(3, sharpness(_gray(corrupt(train, "blur", 3))), adapted=True)
    again = InputDomain.from_state(d.state())
    assert not again.outside(*args, adapted=True, sharpnesses=sharpness(f)).any()
    assert again.outside(*args, sharpnesses=sharpness(f)).all()
    assert (again.blur_admitted, again.blur_admitted_adapted) == (1, 3)
    none = InputDomain().fit(np.zeros((len(g), 1)), g.mean((1, 2)))
    assert none.admit_blur(1, sharpness(g)).blur_admitted == 0


def test_frames_without_anything_to_read_are_outside_and_clean_or_degraded_ones_are_not(
        cartpole_frames):
    """Fitted on real CartPole frames with their contrast: a uniform grey, a uniform colour,
    stripes along one direction only and pixel noise are outside and say why; fresh clean
    frames and every tuning family at every severity but blur stay inside the featureless
    and noise rules (only the blur bound takes the blurred ones); the rules survive a state
    round trip, and a model saved before them judges none of them."""
    from safepred.adaptation.domain import spread

    train, fresh = cartpole_frames
    g = _gray(train) / 255
    a = np.zeros((len(train), 1))
    d = InputDomain().fit(a, g.mean((1, 2)), sharpnesses=sharpness(g), spreads=spread(g),
                          still=1)
    assert d.judges_features and d.edges_always.all() and d.still_max == 10

    def why(frames: np.ndarray, domain: InputDomain = d) -> np.ndarray:
        x = _gray(frames) / 255
        return domain.reasons(x.mean((1, 2)), np.zeros((len(x), 1)), adapted=True,
                              sharpnesses=domain.frame_sharpness(x), spreads=spread(x))

    assert not why(train).any() and not why(fresh).any()
    for family in (f for f in TUNING if f not in ("blur", "motion")):
        for s in (1, 2, 3):
            assert not why(corrupt(fresh, family, s, seed=1)).any(), (family, s)
    for s in (1, 2, 3):  # blurred: the blur bound's, not the featureless rule's
        assert set(why(corrupt(fresh, "blur", s))) == {"frame blurrier than any trained on"}
    s = fresh.shape[1]
    rng = np.random.default_rng(0)
    grey = np.full((1, s, s, 3), 200, np.uint8)
    colour = np.broadcast_to(np.array([90, 160, 40], np.uint8), (1, s, s, 3))
    stripes = np.broadcast_to((np.arange(s) % 2 * 255).astype(np.uint8)[None, :, None, None],
                              (1, s, s, 3))  # edges down the frame, none across it
    noise = rng.integers(0, 256, (1, s, s, 3), dtype=np.uint8)
    featureless = "featureless frame (almost no contrast or no edges)"
    assert why(grey)[0] == why(colour)[0] == why(stripes)[0] == featureless
    assert why(noise)[0] == "frame without structure (noise)"
    again = InputDomain.from_state(d.state())
    assert why(grey, again)[0] == featureless and again.still_max == 10
    assert why(noise, again)[0] == why(noise)[0]
    old = {k: v for k, v in d.state().items()  # a model saved before these rules
           if k not in ("edges_always", "contrast_low", "structure_low", "still_max")}
    before = InputDomain.from_state(old)
    assert not before.judges_features and before.still_max == 0
    assert not why(noise, before).any()


def test_a_few_blank_training_frames_do_not_switch_the_rules_off(cartpole_frames):
    """A camera's warm-up frames in a recording: the rules start from the training frames'
    rare quantiles, not their extremes."""
    from safepred.adaptation.domain import CONTRAST_FLOOR, STILL_CAP, spread

    train, _ = cartpole_frames
    blank = np.full((1, *train.shape[1:]), 200, np.uint8)
    noisy = np.random.default_rng(0).integers(0, 256, (1, *train.shape[1:]), dtype=np.uint8)
    frames = np.concatenate([blank, noisy, np.repeat(train, 10, 0)])  # 2 in 1,222
    g = _gray(frames) / 255
    d = InputDomain().fit(np.zeros((len(g), 1)), g.mean((1, 2)), sharpnesses=sharpness(g),
                          spreads=spread(g), still=10_000)
    assert d.contrast_low > CONTRAST_FLOOR and d.edges_always.all()
    assert d.structure_low > 0.2 and d.still_max == STILL_CAP
    x = _gray(np.concatenate([blank, noisy])) / 255
    why = d.reasons(x.mean((1, 2)), np.zeros((2, 1)), True, d.frame_sharpness(x), spread(x))
    assert why[0].startswith("featureless") and why[1] == "frame without structure (noise)"
