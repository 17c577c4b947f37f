"""Normalisation-statistics adaptation: it undoes a photometric shift in the encoder's
features, touches no weight, and is undone exactly."""

import numpy as np
import pytest
import torch

from safepred.adaptation.norm import NormAdaptation
from safepred.models import VAE


def _fitted_vae():
    torch.manual_seed(0)
    vae = VAE(16, 8)
    clean = torch.rand(512, 3, 16, 16) * 0.6 + 0.2
    vae.train()
    for m in vae.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = None  # the cumulative average: the statistics of the clean frames
    with torch.no_grad():
        for i in range(0, 512, 32):
            vae.encode(clean[i:i + 32])
    return vae.eval(), clean


def _buffers(module):
    return {k: v.clone() for k, v in module.state_dict().items()}


def test_adapting_to_dark_frames_brings_their_latents_back_to_the_clean_ones():
    vae, clean = _fitted_vae()
    dark = clean * 0.4
    with torch.no_grad():
        z_clean, z_dark = vae.encode(clean[:64]), vae.encode(dark[:64])
    norm = NormAdaptation(vae, momentum=0.1, batch=8)
    for frame in dark:
        norm.push(frame)
    with torch.no_grad():
        z_adapted = vae.encode(dark[:64])
    before = (z_dark - z_clean).norm(dim=1).mean()
    after = (z_adapted - z_clean).norm(dim=1).mean()
    assert after < 0.5 * before, (float(before), float(after))
    assert norm.frames == 512


def test_adaptation_changes_no_weight_and_reset_restores_every_buffer():
    vae, clean = _fitted_vae()
    start = _buffers(vae)
    params = {k: v.clone() for k, v in vae.named_parameters()}
    norm = NormAdaptation(vae)
    norm.observe(clean[:16] * 0.3)
    moved = _buffers(vae)
    assert any(not torch.equal(start[k], moved[k]) for k in start if "running" in k)
    assert all(torch.equal(params[k], v) for k, v in vae.named_parameters())
    assert not vae.training and not any(m.training for m in vae.modules())
    with norm.fitted():
        assert all(torch.equal(start[k], v) for k, v in vae.state_dict().items())
    assert all(torch.equal(moved[k], v) for k, v in vae.state_dict().items())
    norm.reset()
    assert all(torch.equal(start[k], v) for k, v in vae.state_dict().items())
    with pytest.raises(ValueError, match="momentum"):
        NormAdaptation(vae, momentum=0)


def test_the_monitor_adapts_in_step_only_for_its_deployment_and_saves_the_fitted_model(tmp_path):
    from tests.test_monitor import _encoder_monitor

    mon = _encoder_monitor()
    fitted = _buffers(mon.predictor)
    mon.set_adaptation("always")
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 80, (40, 16, 16, 3), dtype=np.uint8)
    outs = [mon.step(f, [0.0, 0.0]) for f in frames]
    assert outs[-1]["adapted"].all() and mon.norm.frames == 40
    saved = mon.save(tmp_path / "m.pt")
    assert any(not torch.equal(fitted[k], v) for k, v in mon.predictor.state_dict().items())
    from safepred.monitor import SafetyMonitor

    loaded = SafetyMonitor.load(saved)
    assert all(torch.equal(fitted[k], v) for k, v in loaded.predictor.state_dict().items())
    mon.reset()
    assert all(torch.equal(fitted[k], v) for k, v in mon.predictor.state_dict().items())
    first = [mon.step(f, [0.0, 0.0]) for f in frames[:3]][-1]
    assert not first["adapted"].any()
    mon.set_adaptation("off")
    assert mon.norm is None


@pytest.mark.parametrize("when", ["deployment", "episode"])
def test_the_adapted_statistics_last_a_deployment_or_an_episode_as_configured(when,
                                                                              tmp_path):
    """``monitor.adapt_reset``: a new episode keeps the adapted statistics (deployment)
    or starts again from the fitted ones (episode); the setting survives saving."""
    import dataclasses

    from safepred.monitor import SafetyMonitor
    from tests.test_monitor import _encoder_monitor

    built = _encoder_monitor()
    alarm = built.postprocessor.alarm
    alarm.config = dataclasses.replace(alarm.config, adapt_reset=when)  # the fitted setting
    mon = SafetyMonitor.load(built.save(tmp_path / "fitted.pt"))
    fitted = _buffers(mon.predictor)
    mon.set_adaptation("always")
    frames = np.random.default_rng(2).integers(0, 80, (24, 16, 16, 3), dtype=np.uint8)
    for f in frames:
        mon.step(f, [0.0, 0.0])
    mon.end_episode(failure=False)
    same = all(torch.equal(fitted[k], v) for k, v in mon.predictor.state_dict().items())
    assert same == (when == "episode")
    assert (mon.norm.frames == 0) == (when == "episode")
    loaded = SafetyMonitor.load(mon.save(tmp_path / "m.pt"))
    assert loaded.postprocessor.alarm.config.adapt_reset == when
    from safepred.calibration.alarm import MonitorConfig
    from safepred.errors import ConfigError

    with pytest.raises(ConfigError, match="monitor.adapt_reset must be one of"):
        MonitorConfig(adapt_reset="drive")
    # a deployment's own choice (``configure``, as replay's flags) is checked the same way
    # and changes the monitor's policy, never the saved model's
    other = "deployment" if when == "episode" else "episode"
    loaded.configure(adapt_reset=other, when_shifted="alarm")
    assert (loaded.adapt_reset, loaded.when_shifted) == (other, "alarm")
    assert loaded.postprocessor.alarm.config.adapt_reset == when
    with pytest.raises(ConfigError, match="monitor.adapt_reset must be one of"):
        loaded.configure(adapt_reset="drive")
    with pytest.raises(dataclasses.FrozenInstanceError):
        loaded.postprocessor.alarm.config.adapt_reset = other


def test_an_adapting_monitor_accepts_a_darker_camera_in_step_but_never_a_black_frame():
    """The fitted domain flags frames far darker than training; a monitor that adapts its
    normalisation takes them in ``step`` (where it adapts), not in ``predict`` (where it
    does not), and a black frame stays outside either way."""
    from tests.test_monitor import _encoder_monitor

    mon = _encoder_monitor()
    rng = np.random.default_rng(1)
    mon.postprocessor.fit_domain(rng.uniform(-1, 1, (500, 2)), rng.uniform(0.4, 0.6, 500))
    dark = rng.integers(30, 51, (6, 16, 16, 3), dtype=np.uint8)  # dark, with texture
    plain = [mon.step(f, [0.0, 0.0]) for f in dark][-1]
    assert plain["out_of_domain"]
    mon.set_adaptation("always")
    adapted = [mon.step(f, [0.0, 0.0]) for f in dark][-1]
    assert not adapted["out_of_domain"]
    windows = np.stack([dark[:3]])
    assert mon.predict(windows, np.zeros((1, 3, 2)))["out_of_domain"].all()
    black = [mon.step(f, [0.0, 0.0]) for f in np.zeros((3, 16, 16, 3), np.uint8)][-1]
    assert black["out_of_domain"]


@pytest.mark.parametrize("mode", ["always", "shifted"])
def test_a_recorded_drive_adapts_as_step_would_and_leaves_the_live_statistics(mode):
    """``predict_episode`` over a drive gives ``step``'s answers from a fresh deployment
    (a recorded drive is a stream): the statistics adapt over it, and the live monitor's
    adapted statistics are the same before and after."""
    from tests.test_monitor import _encoder_monitor

    mon = _encoder_monitor()
    mon.set_adaptation(mode)
    if mode == "shifted":  # every frame flagged, so that the shifted mode adapts too
        mon.postprocessor.shift.threshold = -1.0
    rng = np.random.default_rng(5)
    frames = rng.integers(0, 90, (40, 16, 16, 3), dtype=np.uint8)
    actions = rng.normal(size=(40, 2)).astype(np.float32)
    for f in rng.integers(100, 250, (16, 16, 16, 3), dtype=np.uint8):  # a live deployment
        mon.step(f, [0.0, 0.0])
    live = _buffers(mon.predictor)
    drive = mon.predict_episode(frames, actions)
    assert all(torch.equal(live[k], v) for k, v in mon.predictor.state_dict().items())
    mon.reset()
    steps = [mon.step(f, a) for f, a in zip(frames, actions, strict=True)][2:]
    assert np.allclose(drive["p_safe"], np.stack([s["p_safe"] for s in steps]), atol=1e-5)
    assert np.array_equal(drive["adapted"], [bool(np.any(s["adapted"])) for s in steps])
    assert drive["adapted"][-1] and not drive["adapted"][0]
    mon.set_adaptation("off")
    plain = mon.predict_episode(frames, actions)
    assert np.abs(plain["p_safe"] - drive["p_safe"]).max() > 1e-4  # adapting changed them
