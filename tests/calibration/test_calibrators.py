import numpy as np
import pytest

from safepred.calibration.calibrators import CALIBRATORS, _fit, select_calibrator
from safepred.calibration.metrics import ece


def _miscalibrated(n, seed):
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, 1, n)
    y = (rng.random(n) < p).astype(int)
    return np.clip(p**3, 1e-4, 1 - 1e-4), y  # an over-pessimistic predictor


@pytest.mark.parametrize("name", CALIBRATORS)
def test_each_calibrator_lowers_ece_on_fresh_data(name):
    raw, y = _miscalibrated(4000, 0)
    raw_t, y_t = _miscalibrated(4000, 1)
    cal = _fit(name, raw, y, enir_max=2000, rng=np.random.default_rng(0))
    assert ece(cal(raw_t), y_t) < 0.7 * ece(raw_t, y_t)


def test_selection_uses_cal_only_and_skips_failures():
    raw, y = _miscalibrated(3000, 2)
    sel = select_calibrator(raw, y, names=("temperature", "isotonic", "histogram"))
    assert sel.chosen.name in {"temperature", "isotonic", "histogram"}
    assert all("ece" in v or "skipped" in v for v in sel.candidates.values())
    # separable scores: calibrators may fail or do nothing; the selection still returns
    sep = np.r_[np.full(50, 0.01), np.full(50, 0.99)]
    lab = np.r_[np.zeros(50), np.ones(50)]
    sel = select_calibrator(sep, lab, names=("enir", "temperature"))
    assert sel.chosen is not None and "none" in sel.candidates


def test_grouped_selection_refuses_a_calibrator_that_only_fits_its_own_episodes():
    """Episodes differ in their base rate; the raw scores are already calibrated."""
    rng = np.random.default_rng(5)
    ep = np.repeat(np.arange(10), 300)
    chance = np.repeat(rng.uniform(0.2, 0.9, 10), 300)
    raw = np.clip(chance + rng.normal(0, 0.01, len(ep)), 0.01, 0.99)
    y = (rng.random(len(ep)) < chance).astype(float)
    sel = select_calibrator(raw, y, names=("histogram", "isotonic", "temperature"), groups=ep)
    scores = {k: v["ece"] for k, v in sel.candidates.items() if "ece" in v}
    assert set(scores) >= {"none", "histogram"}
    se = next(v["ece_se"] for v in sel.candidates.values() if "ece_se" in v)
    assert sel.candidates[sel.chosen.name]["ece"] <= min(scores.values()) + se
    assert sel.chosen.name in {"none", "temperature"}  # not the bins fitted to its episodes


def _episodes(seed, n_eps=60, per=100, sharpen=1.0, offset=0.0):
    """Episodes with their own chance of safety; raw scores = the chance, sharpened (and
    shifted by ``offset`` in logit)."""
    rng = np.random.default_rng(seed)
    chance = np.repeat(rng.beta(2, 2, n_eps), per) + rng.normal(0, 0.05, n_eps * per)
    chance = np.clip(chance, 0.02, 0.98)
    z = np.log(chance / (1 - chance))
    raw = 1 / (1 + np.exp(-(sharpen * z + offset)))
    y = (rng.random(len(chance)) < chance).astype(float)
    return raw, y, np.repeat(np.arange(n_eps), per)


@pytest.mark.slow  # 20-35 s: with the slow tests, to keep the default run under 5 min
def test_histogram_binning_no_longer_wins_by_being_scored_in_its_own_bins():
    chosen = []
    for seed in range(8):
        raw, y, ep = _episodes(seed, sharpen=1.6)  # over-confident: a smooth map fixes it
        chosen.append(select_calibrator(raw, y, groups=ep, enir_max=1000).chosen.name)
    assert chosen.count("histogram") <= 2, chosen


def test_calibrator_choice_is_never_worse_than_identity_on_fresh_data():
    for seed in range(5):
        raw, y, ep = _episodes(seed)  # already calibrated
        fresh_raw, fresh_y, _ = _episodes(100 + seed)
        cal = select_calibrator(raw, y, groups=ep, enir_max=1000).chosen
        assert ece(cal(fresh_raw), fresh_y, adaptive=True) <= \
            ece(fresh_raw, fresh_y, adaptive=True) + 0.005, cal.name


@pytest.mark.slow  # 20-35 s: with the slow tests, to keep the default run under 5 min
def test_a_small_offset_the_cal_split_cannot_show_is_still_corrected():
    """A class-weighted loss leaves the raw scores offset in logit; with 30 cal episodes the
    offset is within noise of the raw scores' ECE, yet a two-parameter map costs almost no
    variance: a parametric map is preferred to the raw scores on a tie, and fresh ECE falls."""
    names, chosen, raw_ece = [], [], []
    for seed in range(10):
        raw, y, ep = _episodes(seed, n_eps=30, offset=0.15)
        fresh_raw, fresh_y, _ = _episodes(100 + seed, n_eps=400, offset=0.15)
        cal = select_calibrator(raw, y, groups=ep, enir_max=1000).chosen
        names.append(cal.name)
        chosen.append(ece(cal(fresh_raw), fresh_y))
        raw_ece.append(ece(fresh_raw, fresh_y))
    assert "none" not in names, names
    assert np.mean(chosen) < 0.5 * np.mean(raw_ece)


@pytest.mark.parametrize("name", CALIBRATORS)
def test_the_saved_lookup_table_is_the_calibrator_within_its_bound(name):
    """What a model saves, and the exported runtime applies, is the calibrator as a table on
    4,097 logits (monotone but for ENIR's and BBQ's averaged binnings): equal to it (1e-4)
    except within a grid step of a jump of a binning calibrator, where the error is at
    most that jump."""
    from safepred.calibration.calibrators import EPS, TABLE_POINTS

    raw, y = _miscalibrated(4000, 0)
    cal = _fit(name, raw, y, enir_max=2000, rng=np.random.default_rng(0))
    table = cal.as_table()
    z, values = table.table
    assert len(z) == TABLE_POINTS
    if name not in ("enir", "bbq"):  # Bayesian averages of binnings need not be monotone
        assert np.all(np.diff(values) >= -1e-12)
    q = np.random.default_rng(1).uniform(EPS, 1 - EPS, 20000)
    err = np.abs(table(q) - cal(q))
    step = z[1] - z[0]
    jumps = np.flatnonzero(np.abs(np.diff(values)) > 1e-4)  # cells where the map jumps
    logit = np.log(q / (1 - q))
    near = np.zeros(len(q), bool)
    for j in jumps:
        near |= np.abs(logit - z[j]) <= 2 * step
    if name in ("temperature", "logistic", "beta"):
        assert err.max() < 1e-4, err.max()
    else:
        assert err[~near].max() < 1e-4 if (~near).any() else True
        assert err.max() <= np.abs(np.diff(values)).max() + 1e-9


class Cube:
    """A user's calibrator, outside the package: P(safe) -> P(safe) ** (1 / power), with the
    power fitted by least squares on a grid (netcal's fit / transform)."""

    def __init__(self, powers: int = 41) -> None:
        self.grid = np.linspace(0.2, 5.0, powers)
        self.power = 1.0

    def fit(self, scores, labels):
        s, y = np.asarray(scores, float), np.asarray(labels, float)
        self.power = min(self.grid, key=lambda a: float(np.mean((s ** (1 / a) - y) ** 2)))
        return self

    def transform(self, scores):
        return np.asarray(scores, float) ** (1 / self.power)


class Broken:
    def fit(self, scores, labels):
        raise RuntimeError("my calibrator fell over")

    def transform(self, scores):
        return scores


CUBE = f"{__name__}.Cube"


def test_a_users_calibrator_by_class_path_competes_like_the_built_ins():
    """The over-pessimistic scores are P ** 3: the user's power map is the right family,
    so it wins on cal and lowers ECE on fresh data; one that fails is skipped and logged,
    never fatal; its init args come as LightningCLI gives them."""
    raw, y = _miscalibrated(3000, 4)
    sel = select_calibrator(raw, y, names=("temperature", CUBE, f"{__name__}.Broken"))
    assert "ece" in sel.candidates[CUBE] and sel.chosen.name == CUBE
    assert sel.candidates[f"{__name__}.Broken"]["skipped"].startswith("RuntimeError: my ca")
    fresh, y_fresh = _miscalibrated(4000, 5)
    assert ece(sel.chosen(fresh), y_fresh) < 0.5 * ece(fresh, y_fresh)
    assert sel.chosen.model.power == pytest.approx(3.0, abs=0.25)
    spec = {"class_path": CUBE, "init_args": {"powers": 3}}
    sel = select_calibrator(raw, y, names=(spec, {"class_path": CUBE, "init_args": {"powers": 9}}))
    assert {f"{CUBE}(powers=3)", f"{CUBE}(powers=9)"} <= set(sel.candidates)  # kept apart
    assert len(_fit(spec, raw, y, 10, None).model.grid) == 3


@pytest.mark.parametrize("bad, says", [
    ("nosuch", "neither one of"), ("no.such.Module", "does not import"),
    (f"{__name__}.np", r"has no fit\(scores, labels\)"),
    ({"class_path": CUBE, "init_args": {"bogus": 1}}, "unexpected keyword argument 'bogus'")])
def test_a_calibrator_that_cannot_be_used_is_refused_before_any_work(bad, says):
    from safepred.calibration.calibrators import CalibrationConfig
    from safepred.errors import ConfigError

    with pytest.raises(ConfigError, match=f"calibration.names: .*{says}"):
        CalibrationConfig(names=["logistic", bad])
