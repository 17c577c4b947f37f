"""The model card: logged with every registered version, as its description and an artifact,
with what it was trained on and its own test split's numbers."""

import mlflow


def test_every_registered_version_carries_its_card(fitted_model, monkeypatch, tmp_path):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", fitted_model.store)
    client = mlflow.MlflowClient(fitted_model.store)
    v = client.get_model_version_by_alias("safepred-donkey", "champion")
    card = v.description
    run = client.get_run(v.run_id)
    path = client.download_artifacts(v.run_id, "model_card.md", str(tmp_path))
    assert open(path).read() == card
    m, tags, mon = run.data.metrics, run.data.tags, fitted_model.monitor
    assert card.startswith(f"# safepred-donkey v{v.version}")
    assert f"`{tags['data_key']}`" in card and run.info.run_id in card
    assert f"test {int(m['data/units_test'])}" in card
    assert f"val {int(m['data/units_val'])}" in card
    for j, k in enumerate(mon.horizons):
        row = next(r for r in card.splitlines()
                   if r.startswith(f"| {k} | {m[f'test/f1_k{k}']:.3f}"))
        assert f"{m[f'conformal/valid/mean_bound_k{k}']:.3f}" in row
        rule = next(r for r in card.splitlines()
                    if r.startswith(f"| {k} | {mon.calibrators[j].name} |"))
        assert f"{mon.postprocessor.alarm.thresholds[j]:.3f}" in rule
        # what each interval speaks of: its bin's edges in P(safe), and the test windows'
        # bin spans as metrics
        assert ", ".join(f"{e:.2f}" for e in mon.bounds[j].edges) in rule
        assert 0 < m[f"conformal/valid/bin_span_mean_k{k}"] <= m[
            f"conformal/valid/bin_span_max_k{k}"] <= 1
    assert "not about one window alone" in card
    assert f"above {mon.shift.threshold:.2f}" in card
    drives = f"{m['test/episodes/drives']:.0f} test drives"  # and the served alarm per drive
    assert drives in card and next(r for r in card.splitlines() if r.startswith("| any | "))
    domain = mon.postprocessor.domain
    low = domain.sharpness_low
    assert f"sharpness at least {low[0]:.3f} down the frame and {low[1]:.3f} across" in card
    assert (f"blur up to severity {domain.blur_admitted} admitted" if domain.blur_admitted
            else "no blur admitted") in card
    assert "`out_of_domain`" in card and "normalisation adaptation `always`" in card
    assert f"grey std below {domain.contrast_low:.4f}" in card
    assert f"more than {domain.still_max} identical frames in a row" in card
