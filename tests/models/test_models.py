import math

import pytest
import torch

from safepred.models import VAE, VQVAE, LatentForecaster
from safepred.models.forecasters import SequenceModel


def test_vae_and_vqvae_shapes_and_losses():
    x = torch.rand(4, 3, 32, 32)
    vae = VAE(32, 16)
    assert vae.encode(x).shape == (4, 16)
    recon, mu, logvar = vae(x)
    assert recon.shape == x.shape
    assert set(vae.loss(x)) == {"loss", "recon", "kl"}
    vq = VQVAE(32, tokens=4, code_dim=4, codebook_size=16)
    codes = vq.codes(x)
    assert codes.shape == (4, 4) and codes.max() < 16
    assert vq.encode(x).shape == (4, 16)
    loss = vq.loss(x)["loss"]
    loss.backward()
    assert vq.pre.weight.grad is not None  # straight-through: gradients reach the encoder
    with pytest.raises(ValueError, match="multiple of 16"):
        VAE(30)


@pytest.mark.parametrize("kind", ["lstm", "bilstm", "transformer"])
def test_sequence_models(kind):
    seq = SequenceModel(kind, 6, hidden=8)
    assert seq(torch.rand(2, 5, 6)).shape == (2, seq.out_features)


@pytest.mark.parametrize("kind", ["lstm", "transformer"])
def test_forecaster_learns_a_latent_dynamic(kind):
    """Latents rotate by a fixed angle per step; the forecaster must beat 'no change'."""
    torch.manual_seed(0)
    d, m, k = 4, 4, 3
    angle = 0.3
    rot = torch.eye(d)
    c, s = math.cos(angle), math.sin(angle)
    rot[:2, :2] = torch.tensor([[c, -s], [s, c]])
    rot[2:, 2:] = torch.tensor([[c, s], [-s, c]])

    def batch(n=128):
        z = torch.randn(n, d)
        seq = [z]
        for _ in range(m - 1 + k):
            seq.append(seq[-1] @ rot.T)
        seq = torch.stack(seq, 1)
        return seq[:, :m], seq[:, m - 1 + k][:, None, None]  # target (n, K=1, n_out=1, d)

    f = LatentForecaster(kind, d, 0, horizons=1, out_steps=1, hidden=32)
    opt = torch.optim.Adam(f.parameters(), lr=3e-3)
    none = torch.zeros(128, m, 0)
    for _ in range(400):
        x, y = batch()
        loss = torch.nn.functional.mse_loss(f(x, none), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    x, y = batch(512)
    with torch.no_grad():
        mse = torch.nn.functional.mse_loss(f(x, torch.zeros(512, m, 0)), y).item()
    baseline = torch.nn.functional.mse_loss(x[:, -1][:, None, None], y).item()
    assert mse < 0.1 * baseline


def _perturbed_share(perturb, low: float, high: float):
    """A seeded batch in [low, high), ``perturb`` of it, and which images it changed; the
    perturbed batch stays in [0, 1] and about half of it is changed."""
    torch.manual_seed(0)
    x = torch.rand(400, 3, 8, 8) * (high - low) + low
    y = perturb(x)
    assert y.shape == x.shape and y.min() >= 0 and y.max() <= 1
    changed = (y - x).abs().flatten(1).amax(1) > 0
    assert 0.4 < changed.float().mean() < 0.6
    return x, y, changed


def test_photometric_perturbs_a_share_of_the_batch_within_its_range():
    from safepred.models.encoders import photometric, photometric_range

    x, y, _ = _perturbed_share(lambda x: photometric(x, 0.5), 0.2, 0.8)
    lo, hi = photometric_range((float(x.mean((1, 2, 3)).min()),
                                float(x.mean((1, 2, 3)).max())), 0.5)
    means = y.mean((1, 2, 3))
    assert lo <= float(means.min()) and float(means.max()) <= hi
    assert photometric_range((0.2, 0.6), 0.0) == (0.2, 0.6)


@pytest.mark.parametrize("kind", ["vae", "vqvae"])
def test_an_augmented_encoder_trains_for_the_clean_frame_and_evaluates_plainly(kind):
    """Training: a consistency term pulls a perturbed frame's latent to the clean one's;
    eval mode never perturbs (encode is deterministic)."""
    from safepred.models.predictors import make_encoder

    torch.manual_seed(0)
    x = torch.rand(8, 3, 16, 16)
    plain, augmented = make_encoder(kind, 16, 8), make_encoder(kind, 16, 8, augment=0.5)
    assert "consistency" not in plain.train().loss(x)
    out = augmented.train().loss(x)
    assert out["consistency"] > 0 and torch.isfinite(out["loss"])
    augmented.eval()
    assert torch.equal(augmented.encode(x), augmented.encode(x))
    with pytest.raises(ValueError, match="augment, colour and state_weight must be >= 0"):
        make_encoder(kind, 16, 8, augment=-1)
    recoloured = make_encoder(kind, 16, 8, colour=1.0)
    out = recoloured.train().loss(x)
    assert out["consistency"] > 0 and torch.isfinite(out["loss"])


def test_recolour_maps_a_share_of_the_batch_through_random_affine_colour_maps():
    """Each perturbed image is one affine map of its colours (so its layout, the pixels'
    ordering within each mixed channel, survives); the domain sees their intensities."""
    from safepred.models.encoders import augmented_intensities, recolour
    from safepred.models.predictors import make_encoder

    x, y, changed = _perturbed_share(lambda x: recolour(x, 1.0), 0.25, 0.75)
    i = int(torch.nonzero(changed)[0, 0])  # one affine map: solve it back from the pixels
    src = torch.cat([x[i].flatten(1), torch.ones(1, 64)]).T  # (64, 4)
    inside = ((y[i] > 0) & (y[i] < 1)).all(0).flatten()  # pixels no channel clipped
    assert inside.sum() > 8
    fit = torch.linalg.lstsq(src[inside], y[i].flatten(1).T[inside]).solution
    assert torch.allclose(src[inside] @ fit, y[i].flatten(1).T[inside], atol=1e-4)
    encoder = make_encoder("vae", 16, 8, colour=1.0)
    seen = augmented_intensities(encoder, torch.rand(20, 3, 16, 16) * 0.2 + 0.4, draws=5)
    assert len(seen) == 100 and (seen.max() - seen.min()) > 0.2  # wider than the clean 0.4-0.6
    assert len(augmented_intensities(make_encoder("vae", 16, 8), x, 2)) == 0


def test_a_moved_mount_is_the_alignments_own_move():
    """``moved`` turns and rolls a frame exactly as ``adaptation.mount.affine`` / ``warp``
    (the geometric families and the mount check) do, border repeated; ``remount`` moves a
    share of the batch, each image by its own draw within the strength."""
    import numpy as np

    from safepred.adaptation.mount import affine, warp
    from safepred.models.encoders import moved, remount

    torch.manual_seed(0)
    x = torch.rand(3, 3, 16, 20, dtype=torch.float64)  # not square: rows and columns differ
    dx = torch.tensor([3.0, -2.5, 0.0], dtype=torch.float64)
    angle = torch.tensor([0.0, 7.0, -12.0], dtype=torch.float64)
    y = moved(x, dx, angle).numpy()
    for i in range(3):
        want = warp(x[i].numpy(), affine(dx=float(dx[i]), angle=float(angle[i]), size=(16, 20)))
        assert np.abs(y[i] - want).max() < 1e-9
    # a camera squeezed into the frame (4:3 read as square) rolls in its own pixels
    y = moved(x, dx, angle, aspect=4 / 3).numpy()
    for i in range(3):
        want = warp(x[i].numpy(), affine(dx=float(dx[i]), angle=float(angle[i]), size=(16, 20),
                                         aspect=4 / 3))
        assert np.abs(y[i] - want).max() < 1e-9
    assert np.abs(y[1] - moved(x, dx, angle).numpy()[1]).max() > 1e-3
    _, y, changed = _perturbed_share(lambda x: remount(x, 0.1), 0.2, 0.8)
    assert changed.any() and (~changed).any()
    edge = torch.zeros(2, 3, 16, 16)
    edge[..., 8:] = 1.0  # a vertical step at column 8: a sideways move shifts it
    ones = torch.ones(2)
    assert torch.allclose(moved(edge, 2 * ones, 0 * ones)[..., 10:], torch.ones(1))
    assert torch.allclose(moved(edge, 2 * ones, 0 * ones)[..., :9], torch.zeros(1))


@pytest.mark.parametrize("kind", ["vae", "vqvae"])
def test_a_geometric_encoder_trains_for_the_unmoved_frame(kind):
    """With ``geometric`` the perturbed half is a moved view whose latent is pulled to the
    unmoved frame's; eval mode never moves a frame; the strength is bounded."""
    from safepred.models.predictors import make_encoder

    torch.manual_seed(0)
    x = torch.rand(8, 3, 16, 16)
    encoder = make_encoder(kind, 16, 8, geometric=0.1)
    assert encoder.geometric == 0.1
    out = encoder.train().loss(x)
    assert out["consistency"] > 0 and torch.isfinite(out["loss"])
    encoder.eval()
    assert torch.equal(encoder.encode(x), encoder.encode(x))
    with pytest.raises(ValueError, match="geometric in"):
        make_encoder(kind, 16, 8, geometric=0.8)
    # the camera's aspect is part of the encoder's repr (its stage's key) only where set
    plain = repr(make_encoder(kind, 16, 8, geometric=0.1))
    assert "camera_aspect" not in plain
    encoder.camera_aspect = 4 / 3
    assert "camera_aspect=1.33333" in repr(encoder) and repr(encoder) != plain
    assert torch.isfinite(encoder.train().loss(x)["loss"])


def test_augmentation_is_part_of_the_encoder_stage_key():
    from safepred.models import MonolithicSequence
    from safepred.tasks import task_for

    for name in ("augment", "colour", "state_weight", "geometric"):
        specs = [task_for(MonolithicSequence(2, 16, 2, **{name: a}), [2, 4]).stage_spec(
            "encoder") for a in (0.0, 0.5)]
        assert specs[0]["hparams"][name] == 0.0 and specs[1]["hparams"][name] == 0.5
    specs = [task_for(MonolithicSequence(2, 16, 2, frames=f), [2, 4]).stage_spec("encoder")
             for f in ("rgb", "structure")]
    assert specs[0]["hparams"]["frames"] == "rgb"
    assert specs[1]["hparams"]["frames"] == "structure"


def _lane_scene(road, grass, line, size=32):
    """A frame (3, S, S): grass left, road right, a 2-pixel line on their border and a
    1-pixel dash in the road, in the given colours."""
    x = torch.empty(3, size, size)
    x[:] = torch.tensor(grass).view(3, 1, 1)
    x[:, :, size // 2:] = torch.tensor(road).view(3, 1, 1)
    x[:, :, size // 2 - 1:size // 2 + 1] = torch.tensor(line).view(3, 1, 1)
    x[:, 4:12, 3 * size // 4] = torch.tensor(line).view(3, 1)
    return x


def test_structure_keeps_the_lines_and_drops_palette_and_exposure():
    """The structure view of a frame is its thin bright lines: the same under another
    palette (road and grass swapped in brightness), exposure or contrast, and zero on the
    flat regions and the step between them."""
    from safepred.models.encoders import structure

    a = _lane_scene((0.33, 0.33, 0.35), (0.24, 0.47, 0.2), (0.92, 0.92, 0.92))
    b = _lane_scene((0.55, 0.2, 0.5), (0.1, 0.15, 0.3), (0.8, 0.95, 0.75))  # new palette
    dim = (a - 0.5) * 0.5 + 0.3  # darker and lower contrast
    ya, yb, yd = structure(torch.stack([a, b, dim])).unbind(0)
    assert ya.shape == (3, 32, 32) and float(ya.min()) >= 0 and float(ya.max()) < 1
    lines = ya[0] > 0.5
    assert lines[:, 15:17].all() and lines[4:12, 24].all()  # the border line, the dash
    assert float(ya[0][~lines].max()) < 1e-6  # flat regions and steps give nothing
    assert torch.equal(yb[0] > 0.5, lines) and torch.equal(yd[0] > 0.5, lines)
    assert torch.allclose(ya, yd, atol=0.05)


def test_levels_undo_a_camera_that_maps_each_channel_affinely():
    """A white field with a black cart and a brown pole (CartPole's look): its levels are
    the frame itself, and under the mildest dark, haze, contrast and bright cameras they
    are the clean frame again (to the 8-bit rounding); a colour cast, whose red channel
    saturates on the white field, is brought closer; gamma, which keeps black and white,
    is left as it is."""
    import numpy as np

    from safepred.adaptation.corruptions import corrupt
    from safepred.models.encoders import levels

    frame = np.full((1, 64, 64, 3), 255, np.uint8)
    frame[0, 40:46, 20:32] = 0
    frame[0, 15:40, 25:27] = (202, 152, 101)

    def view(x):
        return levels(torch.from_numpy(x).permute(0, 3, 1, 2).float() / 255)

    clean = view(frame)
    assert torch.allclose(clean, torch.from_numpy(frame).permute(0, 3, 1, 2) / 255, atol=1e-6)
    for family in ("dark", "haze", "contrast", "bright"):
        shifted = corrupt(frame, family, 1)
        raw = (torch.from_numpy(shifted).permute(0, 3, 1, 2) / 255 - clean).abs().max()
        assert (view(shifted) - clean).abs().max() < 0.02 < raw, family
    cast = corrupt(frame, "color_cast", 1)
    raw = (torch.from_numpy(cast).permute(0, 3, 1, 2) / 255 - clean).abs().mean()
    assert (view(cast) - clean).abs().mean() < 0.5 * raw
    gamma = corrupt(frame, "gamma", 1)
    assert torch.allclose(view(gamma), torch.from_numpy(gamma).permute(0, 3, 1, 2) / 255,
                          atol=1e-6)


def test_a_levels_encoder_is_exposure_free_and_reconstructs_its_view():
    from safepred.models.encoders import EXPOSURE_FREE, levels
    from safepred.models.predictors import make_encoder

    encoder = make_encoder("vae", 16, 8, frames="levels").train()
    x = torch.rand(4, 3, 16, 16) * 0.5
    assert torch.equal(encoder.view(x), levels(x)) and "levels" in EXPOSURE_FREE
    out = encoder.loss(x)
    assert torch.isfinite(out["loss"])


def test_a_structure_encoder_reconstructs_the_structures_and_needs_a_vae():
    from safepred.models.predictors import make_encoder

    encoder = make_encoder("vae", 16, 8, frames="structure").train()
    x = torch.rand(4, 3, 16, 16)
    out = encoder.loss(x)
    assert torch.isfinite(out["loss"])
    z = encoder.eval().encode(x)
    assert torch.allclose(z, encoder.encode(x * 0.5 + 0.2), atol=1e-3)  # exposure-free
    with pytest.raises(ValueError, match="needs the VAE"):
        make_encoder("vqvae", 16, 8, frames="structure")
    with pytest.raises(ValueError, match="frames must be one of"):
        make_encoder("vae", 16, 8, frames="grey")


@pytest.mark.parametrize("kind", ["vae", "vqvae"])
def test_state_supervision_pulls_the_latent_to_the_true_state(kind):
    """The first S latent values learn the frame's standardized true state (a privileged
    target, training only); without the state in the batch it is a clear error, and an
    encoder without it ignores a state it is given."""
    from safepred.models.predictors import make_encoder

    torch.manual_seed(0)
    x = torch.rand(16, 3, 16, 16)
    state = x[:, 0].mean((1, 2), keepdim=False)[:, None] * 4 - 2  # what the frame shows
    state = torch.cat([state, -state], 1)
    encoder = make_encoder(kind, 16, 8, state_weight=10.0).train()
    opt = torch.optim.Adam(encoder.parameters(), lr=1e-3)
    first = encoder.loss(x, state)["state"].item()
    for _ in range(60):
        opt.zero_grad()
        encoder.loss(x, state)["loss"].backward()
        opt.step()
    assert encoder.loss(x, state)["state"].item() < 0.2 * first
    with pytest.raises(ValueError, match="needs the true states"):
        encoder.loss(x)
    assert "state" not in make_encoder(kind, 16, 8).train().loss(x, state)
    with pytest.raises(ValueError, match="state_weight must be >= 0"):
        make_encoder(kind, 16, 8, state_weight=-1)


def test_views_add_the_invariance_stage_last_and_need_a_vae():
    from safepred.models import CompositeLatentPredictor, MonolithicSequence
    from safepred.tasks import task_for

    def stages(predictor):
        return [s.name for s in task_for(predictor, [2, 4]).stages]

    assert stages(MonolithicSequence(2, 32, latent_dim=8)) == ["encoder", "predictor"]
    viewed = MonolithicSequence(2, 32, latent_dim=8, views=4, views_per_frame=2)
    assert stages(viewed) == ["encoder", "predictor", "invariance"]
    composite = CompositeLatentPredictor(2, 32, latent_dim=8, views=3)
    assert stages(composite) == ["encoder", "forecaster", "evaluator", "invariance"]
    with pytest.raises(ValueError, match="views_per_frame"):
        MonolithicSequence(2, 32, latent_dim=8, views=2, views_per_frame=3)
    with pytest.raises(ValueError, match="VAE"):
        CompositeLatentPredictor(2, 32, latent_dim=8, forecaster="vq_transformer", views=3)


def test_the_invariance_loss_pulls_a_view_to_the_recorded_frames_latent():
    from safepred.models import MonolithicSequence
    from safepred.tasks.stages import INVARIANCE

    torch.manual_seed(0)
    predictor = MonolithicSequence(2, 32, latent_dim=8, views=4)
    frames = torch.rand(16, 3, 32, 32)
    views = (frames * torch.rand(16, 3, 1, 1)).clamp(0, 1)  # another light per frame
    predictor.encoder.eval()  # the stage keeps the fitted batch-norm statistics
    with torch.no_grad():
        target = predictor.encoder.encode(frames)
    batch = {"views": views, "images": frames, "target": target}
    opt = torch.optim.Adam(INVARIANCE.parameters(predictor), lr=1e-3)
    running = {k: v.clone() for k, v in predictor.encoder.state_dict().items() if "running" in k}
    first = INVARIANCE.loss(predictor, batch)[0].item()
    for _ in range(60):
        loss, logits = INVARIANCE.loss(predictor, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert logits is None and loss.item() < 0.2 * first
    assert INVARIANCE.parameters(predictor) == list(predictor.encoder.parameters())
    # batches are standardised by their own statistics; the running ones never move, and
    # the encoder is handed back in the mode it was in
    state = predictor.encoder.state_dict()
    assert all(torch.equal(state[k], v) for k, v in running.items())
    assert not any(m.training for m in predictor.encoder.modules())
