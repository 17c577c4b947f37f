import pytest
import torch

from safepred.adaptation.memo import (
    IMAGE_OPS,
    MEMO,
    augment_image,
    augment_latent,
    equalize,
    marginal_entropy,
    posterize,
    solarize,
)
from safepred.models import CNNEvaluator, LatentEvaluator


def test_image_augmentations_keep_shape_and_range():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(3, 32, 32)
    for _ in range(4 * len(IMAGE_OPS)):
        y = augment_image(x, g)
        assert y.shape == x.shape and y.min() >= 0 and y.max() <= 1
    assert torch.allclose(solarize(torch.tensor([[[0.2, 0.9]]]), 0.5),
                          torch.tensor([[[0.2, 0.1]]]))
    assert posterize(x, 2).unique().numel() <= 4
    eq = equalize(x * 0.3)
    assert eq.max() > 0.9  # spread over the full range


def test_memo_lowers_entropy_and_changes_weights_only_inside_the_call():
    torch.manual_seed(0)
    model = CNNEvaluator(32, outputs=1)
    x = torch.rand(3, 32, 32)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    memo = MEMO(model, views=8, lr=0.05, steps=3)
    g = torch.Generator().manual_seed(1)

    def entropy():
        with torch.no_grad():
            model.eval()
            return marginal_entropy(model(torch.stack([augment_image(x, g) for _ in range(32)])))

    h0 = entropy()
    # adapt without restoring to see the effect of the steps
    memo.episodic = False
    memo.adapt_and_predict(x)
    assert entropy() < h0
    changed = any(not torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert changed
    # episodic (the default): the call leaves the weights exactly as they were
    model.load_state_dict(before)
    memo = MEMO(model, views=8, lr=0.05, steps=3)
    p = memo.predict(torch.stack([x, x]))
    assert p.shape == (2,) and ((p >= 0) & (p <= 1)).all()
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_norm_only_adaptation_and_latent_evaluator():
    model = CNNEvaluator(32, outputs=1)
    memo = MEMO(model, adapt="norm")
    names = {id(p) for p in memo.parameters()}
    assert names and all(id(p) not in names for p in model.head.parameters())
    lat = LatentEvaluator(8, 8)
    m2 = MEMO(lat, augment=augment_latent, views=6, steps=1)
    p = m2.predict(torch.randn(3, 2, 8))
    assert p.shape == (3,)


def test_window_memo_lowers_the_windows_entropy_and_restores_every_head_weight():
    from safepred.adaptation.memo import WindowMEMO, window_entropy
    from tests.test_monitor import _encoder_monitor

    mon = _encoder_monitor()
    predictor = mon.predictor
    before = {k: v.clone() for k, v in predictor.state_dict().items()}
    z = torch.randn(1, mon.window, predictor.encoder.latent_dim)
    a = torch.zeros(1, mon.window, mon.action_dim)
    with torch.no_grad():
        plain = predictor.forward_latents(z, a)
    memo = WindowMEMO(predictor, views=8, lr=0.5, steps=3)
    adapted = memo.logits(z, a)
    assert adapted.shape == plain.shape and not torch.allclose(adapted, plain)
    # MEMO's own objective: the adapted window is more certain than the plain one
    assert window_entropy(adapted) < window_entropy(plain)
    assert all(torch.equal(before[k], v) for k, v in predictor.state_dict().items())
    assert all(p.grad is None for p in predictor.parameters())
    encoder = {id(p) for p in predictor.encoder.parameters()}
    assert memo.params and all(id(p) not in encoder for p in memo.params)
    with pytest.raises(ValueError, match="views"):
        WindowMEMO(predictor, views=1)


def test_the_monitor_runs_memo_in_step_only_and_says_so(tmp_path):
    import numpy as np

    from safepred.monitor import SafetyMonitor
    from tests.test_monitor import _encoder_monitor

    mon = _encoder_monitor()
    frames = np.random.default_rng(0).integers(0, 255, (8, 16, 16, 3), dtype=np.uint8)
    plain = [mon.step(f, [0.0, 0.0]) for f in frames][-1]
    mon.reset()
    mon.set_memo("always", views=4, lr=0.5)
    memo = [mon.step(f, [0.0, 0.0]) for f in frames][-1]
    assert memo["adapted"].all() and not np.allclose(memo["p_safe"], plain["p_safe"])
    # predict and predict_episode run MEMO per window too (stateless: the weights never
    # move), and say where
    windows = np.stack([frames[i:i + mon.window] for i in range(len(frames) - mon.window + 1)])
    zeros = np.zeros((len(windows), mon.window, 2))
    fresh = _encoder_monitor()
    adapted = mon.predict(windows, zeros)
    plain_p = fresh.predict(windows, zeros)["p_safe"]
    assert adapted["adapted"].all() and not np.allclose(adapted["p_safe"], plain_p)
    assert "adapted" not in fresh.predict(windows, zeros)
    episode = mon.predict_episode(frames, np.zeros((len(frames), 2)))
    assert episode["adapted"].all() and episode["p_safe"].shape == adapted["p_safe"].shape
    # a window's answer does not depend on what was scored before it
    assert np.allclose(episode["p_safe"], adapted["p_safe"], atol=1e-5)
    assert np.allclose(mon.predict(windows[::-1], zeros)["p_safe"][::-1], adapted["p_safe"],
                       atol=1e-5)
    assert np.allclose(fresh.predict(windows, zeros)["p_safe"], plain_p)
    assert all(torch.equal(a, b) for a, b in zip(mon.predictor.state_dict().values(),
                                                  fresh.predictor.state_dict().values(),
                                                  strict=True))
    # "shifted": a window is adapted when the shift score flags its own last frame, in step
    # as in predict (the same windows, the same answers)
    mon.reset()
    mon.set_memo("shifted")
    with torch.no_grad():
        latents = mon.predictor.encoder.encode(
            torch.from_numpy(frames[mon.window - 1:]).float().div(255).permute(0, 3, 1, 2))
    mon.postprocessor.shift.threshold = float(np.median(mon.shift.score(latents.numpy())))
    outs = [o for o in (mon.step(f, [0.0, 0.0]) for f in frames) if o["status"] == "scored"]
    flags = [bool(o["shifted"].any()) for o in outs]
    assert [bool(o["adapted"].any()) for o in outs] == flags and 0 < sum(flags) < len(flags)
    batch = mon.predict(windows, zeros)
    assert np.array_equal(batch["adapted"], np.array(flags))
    assert np.allclose(batch["p_safe"], np.stack([o["p_safe"] for o in outs]), atol=1e-5)
    # the config travels with the saved monitor
    from safepred.calibration.alarm import MonitorConfig

    mon.postprocessor.alarm.config = MonitorConfig(memo="always", memo_views=4)
    loaded = SafetyMonitor.load(mon.save(tmp_path / "m.pt"))
    assert loaded.memo_mode == "always" and loaded.memo.views == 4
    with pytest.raises(Exception, match="memo"):
        MonitorConfig(memo="sometimes")
