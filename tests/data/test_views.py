import numpy as np
import pytest

from safepred.data.latents import cache_latents, load_latents
from safepred.data.views import ViewDataset, render_views, training_appearances
from safepred.systems.donkey.sim import DonkeySim


def _mean_colour(images):
    """A stand-in encoder: the frame's mean colour (3 values)."""
    return images.reshape(len(images), -1, 3).mean(1).astype(np.float32), None


def _render(calls):
    env = DonkeySim(image_size=32)

    def render(frames, states, names, appearance, steps):
        calls.append(appearance)
        return env.appearance_views(frames, states, names, appearance, steps)

    return render


def test_training_appearances_are_distinct_seeded_and_never_the_recorded_look():
    a = training_appearances(50, seed=3)
    assert len(set(a.tolist())) == 50 and (a > 0).all()
    np.testing.assert_array_equal(a, training_appearances(50, seed=3))
    assert not np.array_equal(a, training_appearances(50, seed=4))
    with pytest.raises(ValueError, match="at least one"):
        training_appearances(0, seed=0)


def test_views_are_drawn_once_per_appearance_and_reused(donkey_store, tmp_path):
    _, store = donkey_store
    names = store.names()
    calls = []
    out = render_views(store, names, _render(calls), count=4, per_frame=2,
                       out=tmp_path / "views", seed=1, progress=False)
    # each appearance is set up once per episode that uses it, never once per frame
    assert len(calls) <= 4 * len(names)
    for n in names:
        views = np.load(out / f"{n}.npy")
        seen = np.load(out / f"{n}.appearance.npy")
        frames = store.load(n).images
        assert views.shape == (len(frames), 2, *frames.shape[1:]) and views.dtype == np.uint8
        # two distinct appearances per frame, both among the training ones
        assert (seen[:, 0] != seen[:, 1]).all()
        assert set(seen.ravel().tolist()) <= set(training_appearances(4, 1).tolist())
        assert np.abs(views.astype(float) - frames[:, None]).mean() > 5
    assert not list(out.glob(".tmp-*"))
    calls.clear()
    assert render_views(store, names, _render(calls), 4, 2, tmp_path / "views", 1) == out
    assert calls == []  # a complete folder is reused
    with pytest.raises(ValueError, match="views per frame"):
        render_views(store, names, _render(calls), 2, 3, tmp_path / "other", 1)


def test_a_render_that_fails_midway_leaves_nothing_half_written(donkey_store, tmp_path):
    """Views go to disk as they are drawn, under temporary names: a failure leaves no view
    file, no temporary and no DONE, and the next call draws them all, as a fresh one does."""
    _, store = donkey_store
    names = store.names()[:2]
    calls = []
    render = _render(calls)

    def failing(frames, states, state_names, appearance, steps):
        if len(calls) == 3:
            raise RuntimeError("simulator crashed")
        return render(frames, states, state_names, appearance, steps)

    out = tmp_path / "views"
    with pytest.raises(RuntimeError, match="simulator crashed"):
        render_views(store, names, failing, 4, 2, out, seed=1, progress=False)
    assert sorted(p.name for p in out.iterdir()) == []
    render_views(store, names, _render([]), 4, 2, out, seed=1, progress=False)
    fresh = render_views(store, names, _render([]), 4, 2, tmp_path / "fresh", seed=1,
                         progress=False)
    for n in names:
        np.testing.assert_array_equal(np.load(out / f"{n}.npy"), np.load(fresh / f"{n}.npy"))
    assert (out / "DONE").is_file() and not list(out.glob(".tmp-*"))


def test_view_items_pair_a_view_with_its_recorded_frame_and_latent(donkey_store, tmp_path):
    _, store = donkey_store
    names = store.names()[:2]
    views = render_views(store, names, _render([]), 3, 2, tmp_path / "views", 0,
                         progress=False)
    latents = cache_latents(store, _mean_colour, tmp_path / "latents", progress=False)
    ds = ViewDataset(store.root, names, views, latents)
    lengths = [len(store.load(n)) for n in names]
    assert len(ds) == 2 * sum(lengths)
    j = 2 * lengths[0] + 2 * 3 + 1  # the second episode, step 3, second view
    item = ds[j]
    frame = store.load(names[1]).images[3]
    assert item["views"].shape == (3, *frame.shape[:2])
    np.testing.assert_allclose(item["images"].permute(1, 2, 0).numpy() * 255, frame, atol=1e-3)
    np.testing.assert_allclose(item["views"].permute(1, 2, 0).numpy() * 255,
                               np.load(views / f"{names[1]}.npy")[3, 1], atol=1e-3)
    np.testing.assert_allclose(item["target"].numpy(), load_latents(latents, names[1])[0][3])


def test_appearance_batches_hold_one_appearance_and_cover_every_item_once():
    from safepred.data.views import AppearanceBatches

    appearances = np.repeat([7, 3, 9], [10, 25, 4])[np.random.default_rng(0).permutation(39)]
    sampler = AppearanceBatches(appearances, batch_size=8, shuffle=True, seed=1)
    first, second = list(sampler), list(sampler)
    for batches in (first, second):
        assert len(batches) == len(sampler) == 2 + 4 + 1
        assert all(len(set(appearances[b].tolist())) == 1 and len(b) <= 8 for b in batches)
        assert sorted(i for b in batches for i in b) == list(range(39))
    assert first != second  # a new order every epoch
    assert list(AppearanceBatches(appearances, 8, True, seed=1)) == first  # seeded
    fixed = AppearanceBatches(appearances, 8, shuffle=False)
    assert list(fixed) == list(fixed)


def test_statistics_are_estimated_anew_for_the_moved_weights(donkey_store):
    import torch

    from safepred.data.datamodule import uint8_to_chw
    from safepred.models.encoders import VAE
    from safepred.staging import clean_statistics

    _, store = donkey_store
    torch.manual_seed(0)
    encoder = VAE(32, 8).eval()
    frames = np.concatenate([store.load(n).images for n in store.names()])
    bn = [m for m in encoder.modules() if isinstance(m, torch.nn.BatchNorm2d)][0]
    clean_statistics(encoder, store, store.names(), batch=len(frames))
    # every episode one batch (all are as long): the running mean is the features' mean
    with torch.no_grad():
        x = uint8_to_chw(frames)
        feats = []
        hook = bn.register_forward_hook(lambda m, i, o: feats.append(i[0]))
        encoder.encode(x)
        hook.remove()
    torch.testing.assert_close(bn.running_mean, feats[0].mean((0, 2, 3)), rtol=1e-4, atol=1e-5)
    assert not encoder.training and bn.momentum == 0.1  # handed back as it was
