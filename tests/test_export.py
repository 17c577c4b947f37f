"""Export to a torch-free bundle and the onnxruntime monitor: parity with the torch monitor
on fresh drives, imports, damage and the command line."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from safepred.calibration.alarm import MonitorConfig
from safepred.calibration.postprocess import PostProcessor
from safepred.errors import DataError
from safepred.export import export, main
from safepred.models import CompositeLatentPredictor, MonolithicCNN, MonolithicSequence
from safepred.monitor import SafetyMonitor
from safepred.runtime import OnnxMonitor, sha256

KEYS = ("p_safe", "lower", "upper", "raw")


def _same(a: dict, b: dict) -> float:
    """The largest |difference| of the chances; every other output identical."""
    assert set(a) == set(b)
    for k in set(a) - set(KEYS) - {"shift_score"}:
        assert np.array_equal(a[k], b[k]), k
    if "shift_score" in a:
        assert np.allclose(a["shift_score"], b["shift_score"], rtol=1e-3, atol=1e-3)
    return max(float(np.abs(np.asarray(a[k]) - np.asarray(b[k])).max()) for k in KEYS)


def test_the_runtime_gives_the_torch_monitors_answers_on_fresh_drives(fitted_model, tmp_path):
    mon = fitted_model.monitor
    rt = OnnxMonitor.load(export(mon, tmp_path / "bundle"))
    assert rt.adapt == mon.adapt == "always" and rt.horizons == mon.horizons
    worst, steps, alarms = 0.0, 0, 0
    for name in fitted_model.fresh.names():
        ep = fitted_model.fresh.load(name)
        images, actions = np.asarray(ep.images), np.asarray(ep.actions)
        worst = max(worst, _same(mon.predict_episode(images, actions),
                                 rt.predict_episode(images, actions)))
        mon.reset()
        rt.reset()
        for frame, action, safe in zip(images, actions, np.asarray(ep.safe), strict=True):
            a, b = mon.step(frame, action, safe=bool(safe)), rt.step(frame, action, bool(safe))
            assert a["status"] == b["status"] and a["reason"] == b["reason"]
            if a["status"] == "scored":
                worst = max(worst, _same(a, b))
                steps += 1
                alarms += int(a["alarm"].sum())
        assert mon._adapted_frames() == rt._adapted_frames() > 0  # adaptation ran in both
    # an adapted monitor exports its fitted statistics, as it saves them
    again = OnnxMonitor.load(export(mon, tmp_path / "again"))
    x = np.asarray(fitted_model.fresh.load(0).images)[None, :mon.window]
    a = np.asarray(fitted_model.fresh.load(0).actions)[None, :mon.window]
    mon.reset()
    assert _same(mon.predict(x, a), again.predict(x, a)) <= 1e-4
    assert steps > 50 and worst <= 1e-4, (steps, worst)


@pytest.mark.parametrize("predictor", [
    MonolithicSequence(2, 16, 2, kind="transformer", latent_dim=8, hidden=8),
    MonolithicSequence(2, 16, 2, kind="lstm", latent_dim=8, hidden=8),
    CompositeLatentPredictor(2, 16, 2, forecaster="vq_transformer", latent_dim=8, hidden=8),
    MonolithicCNN(2, 32, 2, hidden=8),
], ids=["transformer", "lstm", "vq_transformer", "cnn"])
def test_every_predictor_kind_exports_and_adapts_like_torch(predictor, tmp_path):
    torch.manual_seed(0)
    s = predictor.image_size
    mon = SafetyMonitor(predictor, [3, 6], 3, s, 2,
                        PostProcessor(monitor=MonitorConfig(adapt="always")))
    rt = OnnxMonitor.load(export(mon, tmp_path / "b"))
    rng = np.random.default_rng(0)
    x = rng.integers(0, 256, (5, 3, s, s, 3), dtype=np.uint8)
    a = rng.normal(size=(5, 3, 2)).astype(np.float32)
    assert _same(mon.predict(x, a), rt.predict(x, a)) <= 1e-5
    for frame, action in zip(rng.integers(0, 256, (30, s, s, 3), dtype=np.uint8),
                             rng.normal(size=(30, 2)), strict=True):
        out, got = mon.step(frame, action), rt.step(frame, action)
        assert out["status"] == got["status"]
        if out["status"] == "scored":
            assert _same(out, got) <= 1e-5
    assert rt._adapted_frames() == mon._adapted_frames()


def test_the_runtime_fails_closed_when_a_graph_fails(fitted_model, tmp_path):
    rt = OnnxMonitor.load(export(fitted_model.monitor, tmp_path / "b"))
    ep = fitted_model.fresh.load(0)
    frames, actions = np.asarray(ep.images), np.asarray(ep.actions)
    outs = [rt.step(f, a) for f, a in zip(frames[:rt.window], actions, strict=False)]
    assert outs[-1]["status"] == "scored"

    class Broken:
        def run(self, *args):
            raise RuntimeError("onnxruntime: bad allocation")

    rt.sessions["head"] = Broken()
    out = rt.step(frames[rt.window], actions[rt.window])
    assert out["status"] == "error" and out["alarm"].all() and not out["safe"].any()
    assert out["reason"] == "error: RuntimeError: onnxruntime: bad allocation"


def test_importing_and_running_the_runtime_imports_neither_torch_nor_mlflow(fitted_model,
                                                                              tmp_path):
    bundle = export(fitted_model.monitor, tmp_path / "bundle")
    code = (
        "import sys, numpy as np\n"
        "from safepred.runtime import OnnxMonitor\n"
        f"m = OnnxMonitor.load({str(bundle)!r})\n"
        "r = None\n"
        "for i in range(m.window):\n"
        "    r = m.step(np.zeros((m.image_size, m.image_size, 3), np.uint8), [0.0, 0.3])\n"
        "assert r['status'] == 'scored' and 0 <= r['p_safe'].min() <= 1\n"
        "heavy = [k for k in ('torch', 'mlflow', 'lightning', 'netcal', 'pandas') "
        "if k in sys.modules]\n"
        "assert not heavy, heavy\n"
        "print('OK')\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=os.getcwd()), timeout=120)
    assert proc.returncode == 0 and "OK" in proc.stdout, proc.stderr[-2000:]


def test_a_damaged_or_foreign_bundle_names_itself(fitted_model, tmp_path):
    bundle = export(fitted_model.monitor, tmp_path / "bundle")
    with pytest.raises(DataError, match="not a safepred bundle"):
        OnnxMonitor.load(tmp_path)
    head = bundle / "head.onnx"
    data = bytearray(head.read_bytes())
    data[len(data) // 2] ^= 0xFF
    head.write_bytes(bytes(data))
    with pytest.raises(DataError, match=r"head\.onnx is damaged.*export the model again"):
        OnnxMonitor.load(bundle)
    bundle = export(fitted_model.monitor, tmp_path / "bundle")
    meta = json.loads((bundle / "monitor.json").read_text())
    # an edited setting: without its domain, black frames would come out "safe"
    (bundle / "monitor.json").write_text(json.dumps(
        dict(meta, postprocessor=dict(meta["postprocessor"], domain=None))))
    with pytest.raises(DataError, match=r"monitor\.json is damaged or was edited"):
        OnnxMonitor.load(bundle)
    sums = (bundle / "SHA256SUMS").read_text()
    (bundle / "SHA256SUMS").unlink()
    with pytest.raises(DataError, match="has no SHA256SUMS, so its files cannot be checked"):
        OnnxMonitor.load(bundle)
    (bundle / "SHA256SUMS").write_text(sums)
    (bundle / "monitor.json").write_text(json.dumps(dict(meta, format="safepred-bundle/0")))
    sums = (bundle / "SHA256SUMS").read_text().splitlines()
    (bundle / "SHA256SUMS").write_text("".join(  # a foreign bundle whose sums agree
        f"{sha256(bundle / 'monitor.json')}  monitor.json\n" if line.endswith("monitor.json")
        else line + "\n" for line in sums))
    with pytest.raises(DataError, match="format 'safepred-bundle/0'"):
        OnnxMonitor.load(bundle)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(DataError, match="not a safepred bundle; choose a new folder"):
        export(fitted_model.monitor, tmp_path / "mine")
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def test_the_export_command_writes_a_bundle_from_a_registered_model(fitted_model, tmp_path,
                                                                     monkeypatch, capsys):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", fitted_model.store)
    assert main(["--model_uri", "models:/safepred-donkey@champion",
                 "--out", str(tmp_path / "bundle")]) == 0
    assert "exported models:/safepred-donkey@champion" in capsys.readouterr().out
    out = tmp_path / "bundle"
    assert sorted(p.name for p in out.iterdir()) == ["SHA256SUMS", "encoder.onnx", "head.onnx",
                                                     "monitor.json", "observe.onnx"]
    assert not list(tmp_path.glob(".bundle.tmp-*"))
    rt = OnnxMonitor.load(out)
    x = np.zeros((2, rt.window, rt.image_size, rt.image_size, 3), np.uint8)
    a = np.zeros((2, rt.window, rt.action_dim), np.float32)
    assert _same(fitted_model.monitor.predict(x, a), rt.predict(x, a)) <= 1e-4
    with pytest.raises(DataError, match="images must have shape"):
        rt.predict(x[:, :, :8], a)
    assert main(["--model_uri", str(tmp_path / "nothing.pt"), "--out", str(tmp_path / "b")]) == 2
    assert "neither a monitor file nor" in capsys.readouterr().err
