"""The repeated-draw audit (``benchmarks/coverage.py --draws``) on a synthetic pool with
known chances: the guarantee's own test must find a sound method sound and a broken one
broken."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from coverage import clopper_pearson, repeated_draws  # noqa: E402

from safepred.calibration.calibrators import CalibrationConfig  # noqa: E402
from safepred.calibration.postprocess import ConformalConfig  # noqa: E402


def _pool(n_eps: int = 300, length: int = 30, seed: int = 0, noise: float = 0.0):
    """Episodes whose windows share a chance; the raw score is that chance (plus noise)."""
    rng = np.random.default_rng(seed)
    chance = np.repeat(rng.uniform(0.02, 0.98, n_eps), length)
    y = (rng.random(len(chance)) < chance).astype(np.uint8)[:, None]
    raw = np.clip(chance + rng.normal(0, noise, len(chance)), 1e-4, 1 - 1e-4)[:, None]
    return {"raw": raw, "y": y, "known": np.ones_like(y, bool),
            "episode": np.repeat(np.arange(n_eps), length)}


def test_the_audit_finds_the_valid_bounds_sound_over_draws():
    audit = repeated_draws(_pool(), [5], {"cal": 60, "val": 100, "test": 40},
                           CalibrationConfig(names=["logistic"]),
                           ConformalConfig(q=3, m=60, n=300), draws=12, seed=0)
    bins, draws = audit["bins"], audit["draws"]
    assert {r["draw"] for r in bins} == set(range(12)) and len(draws) == 12
    assert all(r["bins"] == 3 for r in draws)
    misses = sum(r["miss"] for r in bins)
    assert misses <= 0.1 * len(bins)  # 36 bin checks, alpha 0.05
    assert all(r["test_beyond"] <= 1 for r in draws)
    assert all(0 <= r["ece_calibrated"] < 0.1 for r in draws)


def test_the_audit_catches_bounds_too_narrow_for_their_bins():
    # alpha 0.9: bounds that cover a tenth of fresh bins must miss most population rates
    audit = repeated_draws(_pool(noise=0.05), [5], {"cal": 60, "val": 100, "test": 40},
                           CalibrationConfig(names=["logistic"]),
                           ConformalConfig(alpha=0.9, q=3, m=60, n=300), draws=8, seed=1)
    assert np.mean([r["miss"] for r in audit["bins"]]) > 0.3


def test_the_audit_reports_local_coverage_by_tenths_of_p_safe():
    """A bin's bound is a claim about its windows on average: a chance right on average
    over one wide bin but wrong by up to 0.3 within it covers the bin and misses the bands, and
    the audit's bands say so; calibrated chances in narrower bins cover their bands."""
    sound = repeated_draws(_pool(), [5], {"cal": 60, "val": 100, "test": 40},
                           CalibrationConfig(names=["logistic"]),
                           ConformalConfig(q=3, m=60, n=300), draws=6, seed=0)
    bands = sound["bands"]
    assert {r["band"] for r in bands} == set(range(10))
    assert all(0 < r["span"] <= 1 for r in bands)
    assert np.mean([r["miss"] for r in bands]) <= 0.2
    pool = _pool()
    chance = pool["raw"][:, 0]
    pool["raw"] = np.clip(chance + 0.3 * np.sin(4 * np.pi * chance), 1e-4, 1 - 1e-4)[:, None]
    wiggle = repeated_draws(pool, [5], {"cal": 60, "val": 100, "test": 40},
                            CalibrationConfig(names=["temperature"]),
                            ConformalConfig(q=1, m=60, n=300), draws=6, seed=0)
    assert np.mean([r["miss"] for r in wiggle["bins"]]) <= 0.2  # the one bin: covered
    assert np.mean([r["miss"] for r in wiggle["bands"]]) > 0.3  # its bands: not


def test_a_pool_too_small_for_the_splits_is_refused_with_the_fix():
    with pytest.raises(SystemExit, match="collect more"):
        repeated_draws(_pool(n_eps=100), [5], {"cal": 40, "val": 40, "test": 20},
                       CalibrationConfig(), ConformalConfig(), draws=1, seed=0)


def test_clopper_pearson_brackets_the_rate():
    lo, hi = clopper_pearson(2, 40)
    assert lo < 0.05 < hi and clopper_pearson(0, 40)[0] == 0.0


def test_an_audit_is_attached_to_the_registered_versions_card_once(fitted_model):
    import mlflow
    from coverage import attach_audit, summarize_audit

    audit = repeated_draws(_pool(), [5], {"cal": 60, "val": 100, "test": 40},
                           CalibrationConfig(names=["logistic"]),
                           ConformalConfig(q=3, m=60, n=300), draws=6, seed=0)
    summary = summarize_audit(audit, [5])
    r = summary["horizons"][5]
    assert r["draws"] == 6 and r["worst_draws"] == 6 and 0 <= r["worst_misses"] <= 6
    client = mlflow.MlflowClient(fitted_model.store)
    uri = "models:/safepred-donkey@champion"
    champion = client.get_model_version_by_alias("safepred-donkey", "champion")
    card, version = champion.description, champion.version
    try:
        for _ in range(2):  # a later audit replaces the earlier one
            version = attach_audit(client, uri, summary, "6 draws of a synthetic pool")
        v = client.get_model_version("safepred-donkey", version)
        assert v.description.startswith(card.rstrip("\n"))  # the card stays whole
        assert v.description.count("## Repeated-draw audit") == 1
        assert "6 draws of a synthetic pool" in v.description
        assert f"| 5 | {r['worst_misses']} of 6" in v.description
        assert v.tags["audit"].startswith("6 draws: worst bin miss rate")
    finally:  # the shared model's card as the fit wrote it, for the other tests
        client.update_model_version("safepred-donkey", version, description=card)
        client.delete_model_version_tag("safepred-donkey", version, "audit")


def test_the_oracle_sits_beside_the_pixel_model_and_the_probe_reads_every_state(
        fitted_model, monkeypatch, capsys):
    """The fit logs the privileged oracle beside its own test AUROC; the benchmark scores
    the same test windows with both and probes the latents for each recorded state."""
    import oracle

    for k in (3, 6):  # nan where the tiny test split holds one class only
        for key in (f"oracle/auroc_k{k}", f"test/auroc_k{k}"):
            v = fitted_model.results[key]
            assert np.isnan(v) or 0 <= v <= 1
    monkeypatch.setenv("MLFLOW_TRACKING_URI", fitted_model.store)
    monkeypatch.setattr(sys, "argv", ["oracle.py", "--config",
                                      str(fitted_model.root / "tiny.yaml"), "--model",
                                      "models:/safepred-donkey@champion"])
    oracle.main()
    out = capsys.readouterr().out
    rows = [line.split(" | ") for line in out.splitlines() if line.startswith("| ")]
    table = {r[0][2:]: r for r in rows}
    for k in ("3", "6"):  # the fit's oracle, and the pixel model on the same windows
        assert f"{fitted_model.results[f'oracle/brier_k{k}']:.3f}" == table[k][6]
        assert f"{fitted_model.results[f'test/f1_k{k}']:.3f}" == table[k][8]
    from safepred.data.store import EpisodeStore

    store = next((fitted_model.root / "data").glob("store-*"))
    names = EpisodeStore.open(store).manifest["state_names"]
    for name in names:  # the tub fields a Donkey store records, pos/cte among them
        assert len(table[name]) == 5  # R² from four inputs
