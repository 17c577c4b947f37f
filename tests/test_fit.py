import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import mlflow
import numpy as np
import pytest
import yaml

from safepred.fit import run

TINY = {
    "seed_everything": 0,
    "collect": {"system": "donkey", "episodes": 4, "max_steps": 40, "image_size": 32,
                "eval_episodes": 9, "eval_max_steps": 30,
                "progress": False,
                "distill": {"iterations": 1, "episodes_per_iteration": 1, "max_steps": 30,
                            "epochs": 1},
                "controllers": [{"kind": "distilled"}, {"kind": "distilled", "noise": 0.5}]},
    "data": {"horizons": [3, 6], "window": 2, "batch_size": 16, "splits": [0.4, 0.2, 0.2, 0.2]},
    "model": {"predictor": {"class_path": "safepred.models.MonolithicSequence",
                            "init_args": {"latent_dim": 16, "hidden": 16}}},
    "trainer": {"max_epochs": 1, "accelerator": "cpu", "enable_progress_bar": False,
                "enable_model_summary": False},
}


@pytest.fixture()
def tiny_conf(tmp_path, monkeypatch):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlruns/mlflow.db")
    conf = dict(TINY, collect=dict(TINY["collect"], root=str(tmp_path / "data")))
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(conf))
    return path


def test_fit_trains_stages_tests_logs_and_reuses(tiny_conf, tmp_path, capsys):
    results = run(["--config", str(tiny_conf)])
    assert {"test/f1_k3", "test/f1_k6", "test/fpr_k3"} <= set(results)
    client = mlflow.MlflowClient(os.environ["MLFLOW_TRACKING_URI"])
    exp = client.get_experiment_by_name("donkey")
    (run_info,) = client.search_runs([exp.experiment_id])
    assert run_info.data.tags["pipeline"] == "monolithic"
    assert run_info.data.tags["label"] == "at"
    assert run_info.data.tags["encoder"] == "VAE"
    assert run_info.data.tags["forecaster"] == "none"
    assert "test/f1_k3" in run_info.data.metrics
    assert "encoder/val_loss" in run_info.data.metrics
    arts = [a.path for a in client.list_artifacts(run_info.info.run_id)]
    assert "config.yaml" in arts
    metrics = run_info.data.metrics
    for key in ("test/ece_raw_k3", "test/ece_calibrated_k3", "test/brier_calibrated_k6",
                "conformal/valid/coverage", "conformal/paper/coverage",
                "conformal/valid/mean_bound_k6", "conformal/valid/bins_covered_k3",
                "conformal/valid/bins_missed_beyond_noise"):
        assert key in metrics, key
    assert "calibrator_k3" in run_info.data.tags
    # the served alarm per drive of the test split, in steps and (20 Hz) in minutes
    assert metrics["test/episodes/drives"] >= 1
    per_1000 = results["test/episodes/nuisance_per_1000_k3"]
    assert results["test/episodes/nuisance_per_minute_k3"] == pytest.approx(per_1000 * 1.2)
    figures = [a.path for a in client.list_artifacts(run_info.info.run_id, "figures")]
    assert "figures/episodes_lead.png" in figures
    for key in ("warned_k3", "interrupted_any", "nuisance_per_1000_k6", "toggles_per_1000_any",
                "good_runs_k3", "incidents_any", "nuisance_per_minute_k3"):
        assert f"test/episodes/{key}" in results, key
    # the per-bin test report: every bin of every horizon has a verdict, and the tag says
    # how the served bounds fared on test
    report = json.loads(Path(mlflow.artifacts.download_artifacts(
        run_id=run_info.info.run_id, artifact_path="conformal/test_bins_valid.json",
        tracking_uri=os.environ["MLFLOW_TRACKING_URI"])).read_text())
    assert set(report) == {"k3", "k6"}
    assert all(r["verdict"] in ("covered", "missed_within_noise", "missed_beyond_noise",
                                "empty") for rows in report.values() for r in rows)
    assert sum(metrics[f"conformal/valid/bins_{v}_k3"] for v in (
        "covered", "missed_within_noise", "missed_beyond_noise")) == sum(
        r["verdict"] != "empty" for r in report["k3"])
    assert run_info.data.tags["conformal_test"].startswith("valid: ")
    figs = [a.path for a in client.list_artifacts(run_info.info.run_id, "figures")]
    assert "figures/reliability_k3.png" in figs
    assert results["model_uri"] == "models:/safepred-donkey@challenger"
    version = client.get_model_version_by_alias("safepred-donkey", "champion")
    assert version.run_id == run_info.info.run_id
    capsys.readouterr()
    run(["--config", str(tiny_conf), "--trainer.max_epochs=1"])
    out = capsys.readouterr().out
    assert "stage encoder: reusing" in out and "stage predictor: reusing" in out
    # a checkpoint folder that a killed fit left beside the stages is removed by the next
    stages = Path(yaml.safe_load(tiny_conf.read_text())["collect"]["root"]) / "stages"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    left = stages / f".tmp-ckpt-predictor-0123-{dead.pid}"
    left.mkdir()
    (left / "best.ckpt").write_bytes(b"x" * 1000)
    # a setting of the sequence model alone retrains that stage but keeps the encoder
    run(["--config", str(tiny_conf), "--model.predictor.init_args.hidden=8", "--register=false"])
    assert not left.exists() and not list(stages.glob(".tmp-ckpt-*"))
    out = capsys.readouterr().out
    assert "stage encoder: reusing" in out and "stage predictor: reusing" not in out
    assert "stage predictor: training" in out
    # a truncated stage file and a truncated latent file: named in one line, rebuilt
    for path in (*stages.glob("predictor-*.pt"),
                 sorted(next(stages.glob("latents-*")).glob("ep_*.npy"))[0]):
        path.write_bytes(path.read_bytes()[:100])
    again = run(["--config", str(tiny_conf), "--register=false"])
    out = capsys.readouterr().out
    assert "stage predictor: " in out and "is damaged" in out and "training it again" in out
    assert "latent cache" in out and "encoding again" in out
    assert "test/f1_k3" in again


def test_unknown_model_is_rejected(tiny_conf):
    from safepred.fit import main

    assert main(["--config", str(tiny_conf),
                 "--model.predictor=safepred.models.NoSuchPredictor"]) == 2


@pytest.mark.parametrize("typo, hint", [
    ("--data.windw=3", "did you mean 'data.window'"),
    ("--model.predictor.init_args.hiden=3", "did you mean 'model.predictor.init_args.hidden'"),
    ("--conformal.alfa=0.1", "did you mean 'conformal.alpha'")])
def test_a_typo_gets_one_line_naming_the_closest_key(tiny_conf, typo, hint, capsys):
    from safepred.fit import main

    assert main(["--config", str(tiny_conf), typo]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and hint in err[0]


@pytest.mark.parametrize("bad, says", [("--data.horizons=[]", "data.horizons must be"),
                                       ("--collect.image_size=0", "collect.image_size"),
                                       ("--data.root=/no/such/store", "no episode store"),
                                       ("--stage_max_epochs={encodr: 1}", "no predictor has")])
def test_bad_values_get_one_clear_error(tiny_conf, bad, says, capsys):
    from safepred.fit import main

    assert main(["--config", str(tiny_conf), bad]) == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err


@pytest.mark.slow  # ~40 s on 2 cores: CI runs it (.ci/run), make test does not
def test_ddp_on_cpu_with_two_processes(tiny_conf, tmp_path):
    """Lightning's distributed strategies run unchanged (gloo on CPU), a composite pipeline
    included: three stages, each its own fit, and the latent cache shared by both ranks."""
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    cmd = [sys.executable, "-m", "safepred.fit", "--config", str(tiny_conf),
           "--model.predictor=safepred.models.CompositeLatentPredictor",
           "--model.predictor.init_args.latent_dim=16",
           "--model.predictor.init_args.hidden=16", "--trainer.strategy=ddp", "--trainer.devices=2"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    # each rank's own error first: the rank that crashed is not always the last to print
    errors = [line for line in proc.stderr.splitlines()
              if line.startswith("[rank") and "Error:" in line]
    assert proc.returncode == 0, "\n".join(errors) + "\n" + proc.stderr[-2000:]
    assert "test/f1_k3" in proc.stdout
    start = proc.stdout.index("{")
    results = json.loads(proc.stdout[start: proc.stdout.index("}", start) + 1])
    assert set(results) >= {"test/f1_k6", "test/fpr_k6"}


def test_registered_model_loads_in_a_fresh_process_and_predicts(tiny_conf, tmp_path):
    run(["--config", str(tiny_conf)])
    code = (
        "import mlflow, numpy as np, safepred\n"
        "m = mlflow.pyfunc.load_model('models:/safepred-donkey@champion')\n"
        "x = {'images': np.zeros((2, 2, 32, 32, 3), np.uint8),"
        " 'actions': np.zeros((2, 2, 2), np.float32)}\n"
        "df = m.predict(x)\n"
        "assert list(df.columns) == ['window', 'horizon', 'p_safe', 'lower', 'upper', 'label',"
        " 'alarm', 'out_of_domain', 'shifted', 'adapted', 'reason']\n"
        "assert len(df) == 4 and (df.lower <= df.p_safe).all() and (df.p_safe <= df.upper).all()\n"
        "mon = safepred.load('models:/safepred-donkey@champion')\n"
        "out = mon.predict(x['images'], x['actions'])\n"
        "mon.new_episode(); r = None\n"
        "for i in range(2): r = mon.step(x['images'][0, i], x['actions'][0, i])\n"
        "assert np.allclose(r['p_safe'], out['p_safe'][0], atol=1e-5)\n"
        "try:\n"
        "    m.predict({'images': np.zeros((2, 2, 16, 16, 3), np.uint8),"
        " 'actions': x['actions']})\n"
        "    raise SystemExit('a wrong image size was accepted')\n"
        "except Exception as e:\n"
        "    assert 'images must have shape' in str(e) and len(str(e)) < 400, str(e)[:500]\n"
        "f = m.predict({'images': x['images'].astype(np.float32) / 255,"
        " 'actions': x['actions'].astype(np.float64)})\n"
        "assert np.allclose(f.p_safe, df.p_safe, atol=1e-6)\n"
        "# MLflow serving: JSON carries pixels as integers (int64 once parsed)\n"
        "import json\n"
        "from mlflow.models import validate_serving_input\n"
        "body = json.dumps({'inputs': {k: v.tolist() for k, v in x.items()}})\n"
        "s = validate_serving_input('models:/safepred-donkey@champion', body)\n"
        "assert np.allclose(s.p_safe, df.p_safe, atol=1e-6)\n"
        "try:\n"
        "    m.predict({'images': np.full((2, 2, 32, 32, 3), 300), 'actions': x['actions']})\n"
        "    raise SystemExit('pixels of 300 were accepted')\n"
        "except Exception as e:\n"
        "    assert 'integer images must lie in 0..255' in str(e), str(e)[:500]\n"
        "# inputs outside the training data: never a confident safe, whatever the network says\n"
        "d = mon.postprocessor.domain\n"
        "mid = np.full((2, 2, 32, 32, 3), round(255 * d.intensity.mean()), np.uint8)\n"
        "ok = np.broadcast_to((d.action_low + d.action_high) / 2, (2, 2, 2)).astype(np.float32)\n"
        "flat = m.predict({'images': mid, 'actions': ok})  # a uniform frame: nothing to read\n"
        "assert flat.out_of_domain.all() and flat.reason.str.startswith('featureless').all()\n"
        "far = m.predict({'images': mid, 'actions': np.full((2, 2, 2), 1e30, np.float32)})\n"
        "assert far.out_of_domain.all() and far.alarm.all() and (far.label == 'unsafe').all()\n"
        "assert np.isfinite(far.p_safe).all()\n"
        "dark = m.predict({'images': np.zeros_like(mid), 'actions': ok})\n"
        "assert dark.out_of_domain.all() and (dark.label == 'unsafe').all()\n"
        "print('OK', df.p_safe.round(3).tolist())\n"
    )
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "OK" in proc.stdout


def test_uda_reports_normal_ood_mix_for_three_evaluators(tiny_conf):
    results = run(["--config", str(tiny_conf),
                   "--model.predictor=safepred.models.CompositeImagePredictor",
                   "--model.predictor.init_args.latent_dim=16", "--uda.enabled=true",
                   "--uda.samples=24", "--uda.views=2", "--uda.ood_episodes=2",
                   "--register=false"])
    for ev in ("image", "latent", "memo_image"):
        for split in ("normal", "ood", "mix"):
            assert 0 <= results[f"uda/{ev}/{split}_f1"] <= 1
    assert results["uda/samples_ood"] > results["uda/samples_normal"]  # decoded + shifted
    # the shifted episodes are driven by the very controller of the data, not a new one
    root = Path(yaml.safe_load(tiny_conf.read_text())["collect"]["root"])
    (policy,) = (root / "controllers").glob("distilled-*.pt")
    (shifted,) = (root / "ood-shifted" / "controllers").glob("distilled-*.pt")
    assert policy.read_bytes() == shifted.read_bytes()


CONFIGS = sorted(str(p) for p in (Path(__file__).parents[1] / "conf").glob("*.yaml"))
VARIANTS = sorted(str(p) for p in (Path(__file__).parents[1] / "conf").glob("*/*.yaml"))


@pytest.mark.parametrize("extra", [None, *VARIANTS], ids=lambda p: Path(p).stem if p else "base")
@pytest.mark.parametrize("config", CONFIGS, ids=lambda p: Path(p).stem)
def test_shipped_configs_parse(config, extra, capsys):
    """Every system config, alone and with every variant or paper file, is a valid config."""
    argv = ["--config", config] + (["--config", extra] if extra else []) + ["--print_config"]
    with pytest.raises(SystemExit) as exc:
        run(argv)
    assert exc.value.code in (0, None)
    assert "class_path" in capsys.readouterr().out


def test_each_step_reads_only_its_own_split(tiny_conf, monkeypatch):
    """Training and early stopping read train / stop, calibrators and alarms cal, bounds
    val (and cal for their bin count), the report test: val and test never choose a
    checkpoint, and only the bounds read val. A composite pipeline, so that
    all three training stages are checked."""
    from lightning.pytorch import Trainer

    import safepred.staging as staging
    from safepred.calibration.alarm import Alarm
    from safepred.calibration.calibrators import Calibration
    from safepred.calibration.postprocess import Conformal
    from safepred.callbacks import PostProcessCallback
    from safepred.data.datamodule import WindowDataset

    phase, reads = ["setup"], {}
    get = WindowDataset.__getitem__

    def spy(self, j):
        reads.setdefault(phase[0], set()).add(self.split)
        return get(self, j)

    def during(name, fn):
        def wrapped(*args, **kwargs):
            old, phase[0] = phase[0], name
            try:
                return fn(*args, **kwargs)
            finally:
                phase[0] = old
        return wrapped

    monkeypatch.setattr(WindowDataset, "__getitem__", spy)
    monkeypatch.setattr(staging, "fit_stage", during("fit", staging.fit_stage))
    monkeypatch.setattr(PostProcessCallback, "on_test_start",
                        during("postprocess", PostProcessCallback.on_test_start))
    # what each part of the post-processor is fitted on: the labels of which split
    import hashlib

    import safepred.callbacks as callbacks

    def fingerprint(labels):
        return hashlib.sha1(np.ascontiguousarray(labels).tobytes()).hexdigest()

    split_of, fitted_on = {}, {}
    scored = callbacks.scored

    def spy_scored(task, loader):
        out = scored(task, loader)
        split_of[fingerprint(out.labels)] = loader.dataset.split
        return out

    def spy_fit(part, fn):
        def wrapped(self, scores, labels, *rest, **kwargs):
            fitted_on.setdefault(part, set()).add(split_of.get(fingerprint(labels), "?"))
            return fn(self, scores, labels, *rest, **kwargs)
        return wrapped

    monkeypatch.setattr(callbacks, "scored", spy_scored)
    monkeypatch.setattr(Calibration, "fit", spy_fit("calibration", Calibration.fit))
    monkeypatch.setattr(Conformal, "fit", spy_fit("bounds", Conformal.fit))
    monkeypatch.setattr(Conformal, "choose_bins", spy_fit("bins", Conformal.choose_bins))
    monkeypatch.setattr(Alarm, "fit", spy_fit("alarm", Alarm.fit))
    monkeypatch.setattr(Trainer, "test", during("test", Trainer.test))
    run(["--config", str(tiny_conf), "--model.predictor=safepred.models.CompositeLatentPredictor",
         "--model.predictor.init_args.latent_dim=16", "--model.predictor.init_args.hidden=16",
         "--register=false"])
    assert reads["fit"] == {"train", "stop"}
    # the post-processor reads cal (calibrators, bin counts, alarms) and val (bounds only)
    assert reads["postprocess"] == {"cal", "val"}
    assert fitted_on == {"calibration": {"cal"}, "bins": {"cal"}, "alarm": {"cal"},
                         "bounds": {"val"}}
    assert reads["test"] == {"test"}
    assert set(reads) == {"fit", "postprocess", "test"}


@pytest.mark.slow  # ~25 s on 2 cores: CI runs it (.ci/run), make test does not
def test_one_long_donkeycar_tub_trains_end_to_end(tmp_path, monkeypatch):
    """One session of 2,500 records written by donkeycar itself, labelled by pos/cte with a
    threshold, through the README's bring-your-own-data config: cut into gapped blocks,
    trained, calibrated, bounded and tested."""
    tub_v2 = pytest.importorskip("donkeycar.parts.tub_v2")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlruns/mlflow.db")
    inputs = ["cam/image_array", "user/angle", "user/throttle", "user/mode", "pos/cte"]
    types = ["image_array", "float", "float", "str", "float"]
    tub = tub_v2.Tub(str(tmp_path / "tub"), inputs=inputs, types=types)
    rng = np.random.default_rng(0)
    cte = np.cumsum(rng.normal(0, 0.03, 2500))
    cte = 0.6 * np.sin(np.arange(2500) / 60) + 0.2 * (cte - cte.mean()) / cte.std()
    base = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    for i in range(2500):
        img = base.copy()
        col = int(80 + 70 * np.clip(cte[i], -1, 1))
        img[:, col:col + 8] = 255  # the lane marking moves with the offset
        tub.write_record({"cam/image_array": img, "user/angle": float(-cte[i]),
                          "user/throttle": 0.3, "user/mode": "user", "pos/cte": float(cte[i])})
    tub.close()
    byod = {"collect": {"system": "donkey", "root": str(tmp_path / "my_car"),
                        "tubs": [str(tmp_path / "tub")], "image_size": 32,
                        "label": {"key": "pos/cte", "threshold": 0.35}}}
    (tmp_path / "my_car.yaml").write_text(yaml.safe_dump(byod))
    conf = Path(__file__).parents[1] / "conf" / "donkey.yaml"
    results = run(["--config", str(conf), "--config", str(tmp_path / "my_car.yaml"),
                   "--trainer.max_epochs=1", "--model.predictor.init_args.latent_dim=8",
                   "--model.predictor.init_args.hidden=8", "--register=false",
                   "--conformal.m=50", "--conformal.resplits=0"])
    for k in (30, 60, 90):
        assert 0 <= results[f"test/f1_k{k}"] <= 1
        assert results[f"test/windows_k{k}"] > 100
        assert f"conformal/valid/mean_bound_k{k}" in results


@pytest.mark.parametrize("bad", ["--conformal.alpha=1.5", "--conformal.m=0",
                                 "--conformal.methods=[bogus]", "--conformal.methods=[]",
                                 "--calibration.names=[bogus]",
                                 "--stage_max_epochs={encodr: 2}"])
def test_bad_conformal_or_calibration_settings_fail_before_any_work(tiny_conf, bad, capsys):
    from safepred.fit import main

    assert main(["--config", str(tiny_conf), bad]) == 2
    err = capsys.readouterr().err
    assert "conformal" in err or "calibration" in err or "encodr" in err
    root = Path(yaml.safe_load(tiny_conf.read_text())["collect"]["root"])
    assert not root.exists()  # refused before collecting anything


def test_a_users_calibrator_named_by_class_path_is_fitted_and_chosen_like_a_built_in(
        tiny_conf, tmp_path):
    """``calibration.names`` with a class that lives in tests/, not in the package."""
    import mlflow

    from safepred.tracking import tracking_uri

    conf = yaml.safe_load(tiny_conf.read_text())
    conf["calibration"] = {"names": ["logistic", {
        "class_path": "tests.calibration.test_calibrators.Cube", "init_args": {"powers": 9}}]}
    tiny_conf.write_text(yaml.safe_dump(conf))
    results = run(["--config", str(tiny_conf)])
    assert 0 <= results["test/ece_calibrated_k3"] <= 1
    client = mlflow.MlflowClient(tracking_uri())
    run_ = client.search_runs([client.get_experiment_by_name("donkey").experiment_id])[0]
    candidates = json.loads(Path(client.download_artifacts(
        run_.info.run_id, "calibration/candidates_k3.json", str(tmp_path))).read_text())
    assert "ece" in candidates["tests.calibration.test_calibrators.Cube(powers=9)"]
    assert set(run_.data.tags["calibrator"].split(",")) <= {
        "none", "logistic", "tests.calibration.test_calibrators.Cube(powers=9)"}


def test_too_few_episodes_are_refused_before_any_controller_is_distilled(tmp_path, capsys):
    """The default config with one training episode among its evaluation episodes (the
    splits need two): one line, before distillation or collection starts."""
    from safepred.fit import main

    root = tmp_path / "data"
    assert main(["--config", "conf/donkey.yaml", f"--collect.root={root}",
                 "--collect.episodes=1"]) == 2
    err = capsys.readouterr().err
    assert "collect.episodes 1" in err and "at least 2" in err and err.count("\n") == 1
    assert not root.exists()


@pytest.mark.slow  # 20-35 s: with the slow tests, to keep the default run under 5 min
def test_the_run_status_tells_how_the_fit_ended(tiny_conf, monkeypatch, tmp_path):
    """One run per fit, closed once: FAILED when it raises after its stages, KILLED when
    it is terminated mid-way (a stage that finished does not close the run)."""
    import signal
    import time

    from safepred.callbacks import PostProcessCallback

    def broken(self, trainer, pl_module):
        raise RuntimeError("calibration broke")

    with monkeypatch.context() as m:
        m.setattr(PostProcessCallback, "on_test_start", broken)
        with pytest.raises(RuntimeError, match="calibration broke"):
            run(["--config", str(tiny_conf), "--register=false"])
    client = mlflow.MlflowClient(os.environ["MLFLOW_TRACKING_URI"])
    exp = client.get_experiment_by_name("donkey")
    (failed,) = client.search_runs([exp.experiment_id])
    assert failed.info.status == "FAILED"
    # terminated while a later stage trains: KILLED, not FINISHED
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    cmd = [sys.executable, "-m", "safepred.fit", "--config", str(tiny_conf),
           "--model.predictor=safepred.models.CompositeLatentPredictor",
           "--model.predictor.init_args.latent_dim=16",
           "--trainer.max_epochs=200", "--stage_max_epochs={encoder: 1}"]
    stages = Path(yaml.safe_load(tiny_conf.read_text())["collect"]["root"]) / "stages"
    before = set(stages.glob("encoder-*.pt"))
    with open(tmp_path / "fit.log", "w") as log:
        proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.time() + 240
        while time.time() < deadline and not set(stages.glob("encoder-*.pt")) - before:
            assert proc.poll() is None, (tmp_path / "fit.log").read_text()[-2000:]
            time.sleep(0.5)
        time.sleep(3)  # the encoder's trainer has finished; the forecaster trains
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=120)
    runs = client.search_runs([exp.experiment_id], order_by=["start_time DESC"])
    assert runs[0].info.status == "KILLED"


@pytest.mark.slow  # ~40 s: a real kill -9 mid-stage, then another fit
def test_a_fit_killed_hard_is_marked_killed_by_the_next_and_leaves_no_scratch(tiny_conf,
                                                                             tmp_path):
    """kill -9 while a stage trains: nothing can close the run, so it stays RUNNING and its
    epoch checkpoints stay beside the stages; the next fit marks it KILLED and removes
    them."""
    import signal
    import time

    env = dict(os.environ, PYTHONPATH=os.getcwd())
    cmd = [sys.executable, "-m", "safepred.fit", "--config", str(tiny_conf),
           "--trainer.max_epochs=500", "--register=false"]
    stages = Path(yaml.safe_load(tiny_conf.read_text())["collect"]["root"]) / "stages"
    with open(tmp_path / "fit.log", "w") as log:
        proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.time() + 240
        while time.time() < deadline and not list(stages.glob(".tmp-ckpt-encoder-*/*.ckpt")):
            assert proc.poll() is None, (tmp_path / "fit.log").read_text()[-2000:]
            time.sleep(0.5)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    client = mlflow.MlflowClient(os.environ["MLFLOW_TRACKING_URI"])
    exp = client.get_experiment_by_name("donkey")
    (left,) = client.search_runs([exp.experiment_id])
    assert left.info.status == "RUNNING" and list(stages.glob(".tmp-ckpt-*"))
    run(["--config", str(tiny_conf), "--register=false"])
    assert client.get_run(left.info.run_id).info.status == "KILLED"
    assert not list(stages.glob(".tmp-ckpt-*"))


@pytest.mark.slow  # 20-35 s: with the slow tests, to keep the default run under 5 min
def test_a_fit_is_quiet_but_keeps_the_projects_own_warnings(tiny_conf):
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    env.pop("SAFEPRED_VERBOSE", None)
    cmd = [sys.executable, "-m", "safepred.fit", "--config", str(tiny_conf),
           "--trainer.enable_progress_bar=false"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = proc.stdout + proc.stderr
    for noise in ("💡 Tip", "GPU available", "Add type hints", "not writable",
                  "Downloading artifacts", "Validating input example", "\x1b["):
        assert noise not in out, noise
    assert "Created version '1'" in out  # registered: MLflow's own logging did run
    assert "episodes (or blocks) in the cal/val splits" in out  # ours: few cal/val episodes


@pytest.mark.slow  # ~50 s: two fits on a real, tiny file system
def test_a_full_disk_under_the_store_is_one_line_and_leaves_no_model(tiny_conf, tmp_path):
    """The MLflow store on a 1.5 MB tmpfs: the fit fills it while logging the model and
    ends with one line naming the full disk; no version, no model files and no RUNNING
    run are left, and with room again the next fit registers v1."""
    fs = tmp_path / "small"
    fs.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1500k", "tmpfs", str(fs)],
                      capture_output=True).returncode != 0:
        pytest.skip("mounting a tmpfs needs root")
    try:
        env = dict(os.environ, PYTHONPATH=os.getcwd(),
                   MLFLOW_TRACKING_URI=f"sqlite:///{fs}/mlflow.db")
        cmd = [sys.executable, "-m", "safepred.fit", "--config", str(tiny_conf)]
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
        assert proc.returncode == 2, proc.stderr[-3000:]
        last = proc.stderr.strip().splitlines()[-1]
        assert last.startswith("error: the disk is full") and "free space" in last, last
        assert "Traceback" not in proc.stderr
        models = fs / "artifacts" / "models"
        assert not [p for p in models.rglob("*") if p.is_file()]  # no partial model
        subprocess.run(["mount", "-o", "remount,size=60m", str(fs)], check=True)
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
        assert proc.returncode == 0, proc.stderr[-3000:]
        client = mlflow.MlflowClient(env["MLFLOW_TRACKING_URI"])
        exp = client.get_experiment_by_name("donkey")
        status = sorted(r.info.status for r in client.search_runs([exp.experiment_id]))
        assert "RUNNING" not in status and status.count("FINISHED") == 1, status
        (version,) = client.search_model_versions("name = 'safepred-donkey'")
        assert str(version.version) == "1" and version.tags["promoted"] == "true"
    finally:
        # lazily: this process still holds the store open through MLflow's engine
        subprocess.run(["umount", "-l", str(fs)], capture_output=True)


def test_paper_bounds_only_run_end_to_end_and_register(tiny_conf):
    """With only the paper's method the fit runs, registers and serves the paper's bounds."""
    import safepred

    results = run(["--config", str(tiny_conf), "--conformal.methods=[paper]",
                   "--conformal.resplits=2"])
    assert "conformal/paper/coverage_k3" in results
    assert not any(k.startswith("conformal/valid") for k in results)
    monitor = safepred.load(results["model_uri"])
    assert len(monitor.bounds) == 2


def test_metrics_reach_any_logger(tiny_conf, tmp_path):
    """Under another Lightning logger (CSV) the test, calibration and coverage metrics are
    there too: they go through trainer.logger, not an MLflow client."""
    run(["--config", str(tiny_conf), "--register=false",
         "--trainer.logger=lightning.pytorch.loggers.CSVLogger",
         f"--trainer.logger.init_args.save_dir={tmp_path / 'csv'}"])
    names = set()
    for path in (tmp_path / "csv").rglob("metrics.csv"):
        with open(path) as f:
            names |= set(next(csv.reader(f)))
    for key in ("test/f1_k3", "test/ece_calibrated_k6", "test/ece_change_k6",
                "test/ece_change_se_k3", "conformal/valid/coverage_k3",
                "calibration/none_ece_k3", "encoder/val_loss"):
        assert key in names, key


def test_the_monitor_replays_a_registered_model_over_fresh_and_shifted_episodes(tiny_conf,
                                                                               tmp_path,
                                                                               capsys):
    """``safepred replay``: fresh simulator episodes frame by frame, a CSV per
    drive, figures, online intervals, the shift signal's AUROC, an MLflow run of its own."""
    from safepred.replay import main as replay_main

    results = run(["--config", str(tiny_conf), "--monitor.max_fpr=0.2"])
    out = tmp_path / "replay"
    code = replay_main(["--config", str(tiny_conf), "--model_uri", results["model_uri"],
                        "--episodes", "3", "--shift", "true", "--online.enabled", "true",
                        "--online.min_count", "5", "--figures", "1", "--out", str(out),
                        "--oracle", "true", "--progress", "false"])
    assert code == 0
    printed = capsys.readouterr().out
    printed = json.loads(printed[printed.rindex("\n{"):])
    csvs = sorted(out.glob("*.csv"))
    assert len(csvs) == 3 and len(list(out.glob("*.png"))) == 1
    head = csvs[0].read_text().splitlines()[0].split(",")
    assert {"p_safe_k3", "lower_k6", "alarm_k3", "true_k6", "shift_score", "out_of_domain",
            "adapted"} <= set(head)
    # the summary says how often the answer was outside the domain or adapted
    assert 0 <= printed["out_of_domain_fraction"] <= 1 and 0 <= printed["adapted_fraction"] <= 1
    client = mlflow.MlflowClient(os.environ["MLFLOW_TRACKING_URI"])
    exp = client.get_experiment_by_name("donkey-monitor")
    (replayed,) = client.search_runs([exp.experiment_id])
    m = replayed.data.metrics
    assert "shift_auroc" in m and 0 <= m["shift_auroc"] <= 1
    assert "static_coverage_k3" in m and "fpr_alarm_k3" in m and "ece_k3" in m
    # the in-loop AUROC is that of the served chance over the windows with a known outcome
    import pandas as pd

    from safepred.calibration.metrics import auroc

    rows = pd.concat([pd.read_csv(c) for c in csvs]).dropna(subset=["true_k3"])
    expected = auroc(rows["p_safe_k3"].to_numpy(), rows["true_k3"].to_numpy())
    assert m["auroc_k3"] == pytest.approx(expected, abs=0.01, nan_ok=True)
    assert any(k.startswith("online_coverage") for k in m)
    # beside it, the state oracle fitted on these drives' own true states (nan, and not
    # logged, where 3 tiny drives leave a fold one outcome to learn from)
    assert {"oracle_auroc_k3", "oracle_f1_k6"} <= set(printed)
    assert {k for k in printed if k.startswith("oracle_")
            and np.isfinite(printed[k])} <= set(m)
    # the drives replayed are plain episodes: a config whose evaluation episodes are
    # longer replays the same drives instead of refusing the collected ones
    again = tmp_path / "again"
    assert replay_main(["--config", str(tiny_conf), "--model_uri", results["model_uri"],
                        "--episodes", "3", "--shift", "true", "--collect.eval_max_steps", "99",
                        "--figures", "0", "--out", str(again), "--log", "false",
                        "--progress", "false"]) == 0

    def drive(path, columns=("t", "safe", "p_safe_k3")):
        with path.open() as f:
            return [[row[c] for c in columns] for row in csv.DictReader(f)]

    assert [drive(p) for p in sorted(again.glob("*.csv"))] == [drive(p) for p in csvs]
    # the same drives drawn again in the own look: the same outcomes, other frames
    own = tmp_path / "own"
    assert replay_main(["--config", str(tiny_conf), "--model_uri", results["model_uri"],
                        "--episodes", "3", "--shift", "true", "--look", "own",
                        "--figures", "0", "--out", str(own), "--log", "false",
                        "--progress", "false"]) == 0
    truth = ("t", "safe", "true_k3", "true_k6")
    assert [drive(p, truth) for p in sorted(own.glob("*.csv"))] == \
        [drive(p, truth) for p in csvs]
    # ... that look familiar: the shift score falls
    def score(paths):
        return np.mean([float(r[1]) for p in paths for r in drive(p, ("t", "shift_score"))])

    assert score(sorted(own.glob("*.csv"))) < score(csvs)
    for bad in (["--look", "palette"], ["--look", "own", "--tub", str(tmp_path)],
                ["--oracle", "true", "--episodes", "1"]):
        assert replay_main(["--config", str(tiny_conf), "--model_uri", results["model_uri"],
                            *bad, "--log", "false"]) == 2
    # under a camera degradation, adapting, recalibrating and alarming when shifted
    code = replay_main(["--config", str(tiny_conf), "--model_uri", results["model_uri"],
                        "--episodes", "2", "--degrade", "dark-2", "--adapt", "always",
                        "--adapt_momentum", "0.6",
                        "--when_shifted", "alarm", "--online.enabled", "true",
                        "--online.recalibrate", "true", "--figures", "0",
                        "--out", str(tmp_path / "dark"), "--progress", "false"])
    assert code == 0
    runs = client.search_runs([exp.experiment_id], "tags.degrade = 'dark-2'")
    assert len(runs) == 1 and runs[0].data.tags["adapt"] == "always"
    assert runs[0].data.tags["adapt_momentum"] == "0.6"
    assert runs[0].data.metrics["adapted_fraction"] > 0  # adapting is said, step by step
    assert replay_main(["--config", str(tiny_conf), "--model_uri", results["model_uri"],
                        "--degrade", "fog-2", "--log", "false"]) == 2


def test_a_fit_gives_the_same_model_whether_or_not_it_collected_its_data(tiny_conf):
    """Collecting (distilling the policy) uses torch's generator; the fit seeds again after
    it, so the second fit on the collected data (its stages removed) trains the same."""
    import shutil

    first = run(["--config", str(tiny_conf), "--register=false"])
    root = Path(yaml.safe_load(tiny_conf.read_text())["collect"]["root"])
    shutil.rmtree(root / "stages")
    second = run(["--config", str(tiny_conf), "--register=false"])
    for key in ("test/f1_k3", "test/ece_raw_k6", "conformal/valid/mean_bound_k3"):
        assert first[key] == pytest.approx(second[key], abs=1e-6), key


def test_the_domain_of_a_structure_encoder_admits_any_exposure(donkey_store):
    """An encoder of the frames' structures reads no exposure, so its valid input domain
    spans every mean intensity but nearly black and nearly white frames; an RGB encoder's
    is what its training frames showed."""
    from types import SimpleNamespace

    from safepred.adaptation.domain import ADAPTED_INTENSITY, InputDomain
    from safepred.engine import train_inputs
    from safepred.models.predictors import make_encoder

    _, store = donkey_store  # its episodes as the training split
    dm = SimpleNamespace(store=store, names=list(range(len(store))),
                         episode_splits={"train": np.arange(len(store))})
    actions, rgb, *_ = train_inputs(dm, make_encoder("vae", 32, 8))
    assert len(actions) and ADAPTED_INTENSITY[0] < rgb.min() <= rgb.max() < ADAPTED_INTENSITY[1]
    fitted = InputDomain().fit(actions, rgb)
    free = InputDomain().fit(actions, rgb, exposure_free=True)
    assert np.allclose(free.intensity, ADAPTED_INTENSITY)
    a = np.repeat(actions[:1], 4, 0)  # an action seen in training
    frames = np.array([0.01, 0.1, 0.9, 0.99])  # nearly black, dark, bright, nearly white
    assert free.outside(frames, a).tolist() == [True, False, False, True]
    assert fitted.outside(frames, a).tolist() == [True, True, True, True]


@pytest.mark.slow  # ~40 s on 2 cores: CI runs it (.ci/run), make test does not
def test_the_invariance_stage_reads_new_palettes_as_the_familiar_look(tiny_conf, capsys):
    import torch

    import safepred
    from safepred.data.views import AppearanceBatches, ViewDataset, view_episodes
    from safepred.models.encoders import VAE, batch_statistics

    conf = yaml.safe_load(tiny_conf.read_text())
    conf["model"]["predictor"]["init_args"].update(views=6, views_per_frame=2)
    conf["stage_max_epochs"] = {"invariance": 6}
    tiny_conf.write_text(yaml.safe_dump(conf))
    run(["--config", str(tiny_conf)])
    out = capsys.readouterr().out
    assert "stage invariance: training" in out
    stages = Path(conf["collect"]["root"]) / "stages"
    (views,) = stages.glob("views-*")
    (before,) = stages.glob("encoder-*.pt")
    (after,) = stages.glob("invariance-*.pt")
    # the targets: the latents the trained encoder gave the recorded frames
    (latents,) = [p for p in stages.glob("latents-*") if p.name[8:] == before.stem[8:]]

    def gaps(path):
        encoder = VAE(32, 16)
        encoder.load_state_dict(torch.load(path, weights_only=True))
        encoder.eval()
        from safepred.data.datamodule import SequenceDataModule

        dm = SequenceDataModule(str(next(Path(conf["collect"]["root"]).glob("store-*"))),
                                window=2, horizons=[3, 6], splits=[0.4, 0.2, 0.2, 0.2])
        ds = ViewDataset(dm.root, view_episodes(dm)["train"], views, latents)
        v, c = [], []
        # as the stage and an adapting monitor read them: one appearance per batch, each
        # standardised by its own statistics
        for batch in AppearanceBatches(ds.appearances, 64, shuffle=False):
            items = [ds[j] for j in batch]
            t = torch.stack([i["target"] for i in items])
            with torch.no_grad(), batch_statistics(encoder):
                v.append(encoder.encode(torch.stack([i["views"] for i in items])) - t)
                c.append(encoder.encode(torch.stack([i["images"] for i in items])) - t)
        return [torch.cat(x).pow(2).sum(1).mean().item() for x in (v, c)]

    view0, clean0 = gaps(before)
    view1, clean1 = gaps(after)
    assert clean0 < view0  # the trained encoder reads a new palette elsewhere
    assert view1 < 0.5 * view0  # after the stage it reads it as the familiar look
    assert clean1 < 0.1 * view0  # and the familiar look stays where it was
    # the registered monitor serves the invariant encoder
    monitor = safepred.load("models:/safepred-donkey@champion")
    served = torch.load(after, weights_only=True)
    assert all(torch.equal(monitor.encoder.state_dict()[k], v) for k, v in served.items()
               if not k.startswith(("dec", "fc_dec")) and not k.endswith(
               ("running_mean", "running_var", "num_batches_tracked")))
    # and its valid input domain spans the intensities of the views it was trained on
    lo, hi = monitor.postprocessor.domain.intensity
    means = np.concatenate([np.load(p).mean((2, 3, 4)).ravel() / 255
                            for p in views.glob("*[0-9].npy")])
    assert lo <= means.min() and means.max() <= hi
    # recorded tubs cannot be drawn again: one clear error
    conf["collect"]["tubs"] = [str(p) for p in
                               sorted((Path(conf["collect"]["root"]) / "tubs").iterdir())]
    conf["collect"]["label"] = {"key": "pos/cte", "threshold": 0.35}
    tiny_conf.write_text(yaml.safe_dump(conf))
    from safepred.fit import main

    assert main(["--config", str(tiny_conf), "--register=false"]) == 2
    err = capsys.readouterr().err
    assert "init_args.views" in err and "Traceback" not in err


def test_an_interrupt_that_a_library_wrapped_still_reads_as_an_interrupt():
    """SIGTERM during an MLflow write surfaces as MlflowException raised from the
    store's AssertionError, raised while handling the KeyboardInterrupt: the fit must
    still close its run KILLED, not FAILED."""
    from mlflow.exceptions import MlflowException

    from safepred.engine import interrupted

    def write():
        try:
            try:
                raise KeyboardInterrupt("signal 15")
            except KeyboardInterrupt:
                raise AssertionError  # noqa: B904 (as sqlalchemy's commit does)
        except AssertionError as e:
            raise MlflowException("commit failed") from e

    with pytest.raises(MlflowException) as err:
        write()
    assert interrupted(err.value)
    assert not interrupted(MlflowException("disk full"))
    assert not interrupted(RuntimeError("calibration broke"))
