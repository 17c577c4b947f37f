import math

import numpy as np
import pytest

from safepred.calibration.conformal import adaptive_bins, concali, empirical_coverage

ALPHA = 0.05


def _sim(n, rng, bias=0.02):
    """Known true chances p; the predictor is off by ``bias``."""
    p = rng.uniform(0, 1, n)
    return np.clip(p + bias, 0, 1), (rng.random(n) < p).astype(float)


def _coverage(method, bin_size, repeats=12, q=10):
    covs = []
    for r in range(repeats):
        rng = np.random.default_rng(1000 * bin_size + r)
        gv, pv = _sim(bin_size * q, rng)
        gt, pt = _sim(bin_size * q, rng)
        bounds = concali(gv, pv, ALPHA, q=q, m=200, n=1000, method=method, seed=r)
        covs.append(empirical_coverage(bounds, gt, pt, seed=r + 7)["per_bin"])
    return np.concatenate(covs)


@pytest.mark.parametrize("bin_size", [300, 3000])
def test_valid_variant_covers_fresh_test_data(bin_size):
    per_bin = _coverage("valid", bin_size)
    # bin-level outcomes over repeated random splits: binomial tolerance, not one seed
    tol = 2.5 * math.sqrt(ALPHA * (1 - ALPHA) / len(per_bin))
    assert per_bin.mean() >= 1 - ALPHA - tol


def test_paper_method_falls_short_at_small_bins():
    assert _coverage("paper", 300).mean() < 0.9


def test_intervals_and_bins():
    rng = np.random.default_rng(0)
    g, phi = _sim(5000, rng)
    b = concali(g, phi, q=5, m=100, n=200)
    lo, hi = b.interval(np.array([0.0, 0.5, 1.0]))
    assert (lo <= hi).all() and lo[0] == 0 and hi[-1] == 1
    assert len(b.table()) == 5 and b.mean_bound > 0
    assert b.edges[0] == 0 and b.edges[-1] == 1 and (np.diff(b.edges) >= 0).all()


def _episodes(rng, n_eps, length=200):
    """Windows of one episode share a chance the predictor only sees with an episode-level
    error, so a bin's outcomes vary by episode: bins hold few independent draws."""
    ep_chance = rng.uniform(0.05, 0.95, n_eps)
    ep_error = rng.normal(0, 0.1, n_eps)
    p = np.repeat(ep_chance, length)
    g = np.clip(p + np.repeat(ep_error, length) + rng.normal(0, 0.02, len(p)), 0, 1)
    return g, (rng.random(len(p)) < p).astype(float), np.repeat(np.arange(n_eps), length)


def test_valid_variant_with_correlated_episodes_covers_fresh_episodes():
    covs = []
    for r in range(12):
        rng = np.random.default_rng(r)
        gv, pv, ev = _episodes(rng, 40)
        gt, pt, _ = _episodes(rng, 40)
        b = concali(gv, pv, ALPHA, q=5, m=200, n=1000, method="valid", seed=r, groups=ev)
        covs.append(empirical_coverage(b, gt, pt, seed=r)["per_bin"])
        if r == 0:
            iid = concali(gv, pv, ALPHA, q=5, m=200, n=1000, method="valid", seed=r)
            assert b.mean_bound > iid.mean_bound  # clustering widens the bound
    per_bin = np.concatenate(covs)
    per_bin = per_bin[np.isfinite(per_bin)]
    tol = 2.5 * math.sqrt(ALPHA * (1 - ALPHA) / len(per_bin))
    assert per_bin.mean() >= 1 - ALPHA - tol


def test_bins_never_split_tied_scores():
    """Plateaus of a calibrator (isotonic, histogram binning) stay in one bin, so a new
    score is judged by the bin its equals were fitted in."""
    rng = np.random.default_rng(0)
    g = np.concatenate([np.full(600, 0.97), rng.uniform(0, 0.9, 400)])
    phi = (rng.random(len(g)) < g).astype(float)
    b = concali(g, phi, q=10, m=100, n=200, groups=np.arange(len(g)) // 50)
    assert len(b.bounds) < 10 and b.bin_counts.sum() == len(g)
    assert (b.bin_counts[b.bin_of(np.array([0.97]))] == 600).all()
    assert (np.diff(b.edges) > 0).all()
    assert all(row["episodes"] >= 1 for row in b.table())


def test_resplit_coverage_of_valid_bounds_on_episodes():
    """Re-splitting held-out episodes estimates the coverage over draws of fit and test."""
    from safepred.calibration.conformal import resplit_coverage

    rng = np.random.default_rng(3)
    g, phi, eps = _episodes(rng, 60, length=100)
    valid = resplit_coverage(g, phi, eps, ALPHA, q=5, m=200, n=1000, method="valid",
                             repeats=10)
    paper = resplit_coverage(g, phi, eps, ALPHA, q=5, m=200, n=1000, method="paper",
                             repeats=10)
    assert valid["coverage"] >= 0.9 > paper["coverage"]
    assert valid["mean_bound"] > paper["mean_bound"]
    assert 0 <= valid["coverage_q10"] <= valid["coverage"]
    with pytest.raises(ValueError, match="too few"):
        resplit_coverage(g[:300], phi[:300], eps[:300])


@pytest.mark.parametrize("kwargs", [{"alpha": 1.0}, {"alpha": 1.5}, {"alpha": 3}, {"alpha": 0},
                                    {"alpha": -0.1}, {"m": 0}, {"n": 0}, {"q": 0},
                                    {"method": "bogus"}])
def test_meaningless_settings_are_refused(kwargs):
    rng = np.random.default_rng(0)
    g = rng.uniform(0, 1, 200)
    with pytest.raises(ValueError, match="conformal"):
        concali(g, (rng.random(200) < g).astype(float), **kwargs)


def _drifting_episodes(rng, n_eps, length=120):
    """Each episode's chance drifts along it and the predictor has an episode-level error:
    windows of an episode are correlated, so bins hold few independent draws."""
    start = rng.uniform(0.05, 0.95, n_eps)
    drift = rng.normal(0, 0.1, n_eps)
    p = np.clip(start[:, None] + drift[:, None] * np.linspace(0, 1, length)[None],
                0.01, 0.99).ravel()
    g = np.clip(p + np.repeat(rng.normal(0, 0.05, n_eps), length)
                + rng.normal(0, 0.02, len(p)), 0, 1)
    return g, (rng.random(len(p)) < p).astype(float), np.repeat(np.arange(n_eps), length)


@pytest.mark.parametrize("n_eps", [30, 300])
def test_valid_bounds_cover_fresh_episodes_bin_by_bin(n_eps):
    """Per-bin coverage of fresh episodes >= 1 - alpha in every bin, over repeated draws of
    val and test (a binomial tolerance on the repeats), with the pooled correlation."""
    repeats, q = 16, 5
    per_bin = []
    for r in range(repeats):
        rng = np.random.default_rng(100 * n_eps + r)
        gv, pv, ev = _drifting_episodes(rng, n_eps)
        gt, pt, _ = _drifting_episodes(rng, n_eps)
        b = concali(gv, pv, ALPHA, q=q, m=200, n=1000, method="valid", seed=r, groups=ev)
        per_bin.append(empirical_coverage(b, gt, pt, seed=r)["per_bin"])
    per_bin = np.array(per_bin)
    tol = 2.5 * math.sqrt(ALPHA * (1 - ALPHA) / repeats)
    assert (np.nanmean(per_bin, 0) >= 1 - ALPHA - tol).all(), np.nanmean(per_bin, 0)
    assert np.nanmean(per_bin) >= 1 - ALPHA


def test_an_event_free_bin_borrows_the_correlation_and_shrinks_with_episodes():
    """A bin with no unsafe window gets its correlation from the other bins (not the fully
    correlated worst case), so its bound shrinks as its episodes grow."""
    from safepred.calibration.conformal import pooled_correlation

    widths = []
    for n_safe in (10, 40, 160):
        rng = np.random.default_rng(n_safe)
        g, phi, eps = _drifting_episodes(rng, 60)
        g = np.clip(g, 0, 0.9)
        safe_g = np.ones(n_safe * 50)  # episodes of all-safe windows, scored 1
        safe_eps = 1000 + np.repeat(np.arange(n_safe), 50)
        g, phi = np.concatenate([g, safe_g]), np.concatenate([phi, np.ones(len(safe_g))])
        eps = np.concatenate([eps, safe_eps])
        b = concali(g, phi, ALPHA, q=8, m=200, n=1000, method="valid", seed=0, groups=eps)
        widths.append(float(b.bounds[b.bin_of(np.array([0.995]))][0]))
    assert widths[0] > widths[1] > widths[2], widths
    # the pooled estimate sees the correlation of the bins that have events
    rng = np.random.default_rng(0)
    g, phi, eps = _drifting_episodes(rng, 200)
    from safepred.calibration.conformal import adaptive_bins

    rho, draws = pooled_correlation(phi, eps, adaptive_bins(g, 5)[1], 50, rng)
    assert 0 < rho < 1 and draws.shape == (50,)
    iid_rho, _ = pooled_correlation(phi, np.arange(len(phi)) // 1, adaptive_bins(g, 5)[1], 5,
                                    rng)
    assert iid_rho == 0.0  # one window per episode: nothing to correlate


def test_a_bin_whose_episodes_are_more_alike_gets_its_own_higher_correlation():
    """Drives heading for a failure have windows far more alike than cruising ones: the
    correlation pooled over bins understates theirs, so their bin borrows its own
    (shrunk towards the pooled one); an event-free bin and a less correlated bin keep the
    pooled correlation."""
    from safepred.calibration.conformal import (
        PRIOR_EPISODES,
        bin_correlation,
        pooled_correlation,
    )

    rng = np.random.default_rng(0)
    eps, length = 200, 40
    groups = np.repeat(np.arange(eps), length)
    trouble = np.repeat(np.arange(eps) % 4 == 0, length)
    chance = np.where(trouble, np.repeat(rng.choice([0.02, 0.7], eps), length), 0.8)
    phi = (rng.random(len(chance)) < chance).astype(float)
    phi[np.repeat(np.arange(eps) % 4 == 1, length)] = 1.0  # a bin of only safe windows
    members = [np.flatnonzero(trouble), np.flatnonzero(np.repeat(np.arange(eps) % 4 == 1,
                                                                 length)),
               np.flatnonzero(np.repeat(np.arange(eps) % 4 >= 2, length))]
    pooled_hat, pooled = pooled_correlation(phi, groups, members, 200, rng)
    own_hat = pooled_correlation(phi, groups, [members[0]], 200, rng)[0]
    assert own_hat > pooled_hat + 0.1  # the troubled drives are more alike than the pool
    rho = bin_correlation(phi, groups, members[0], pooled, rng)
    assert np.all(rho >= pooled)
    n = eps // 4
    expected = (n * own_hat + PRIOR_EPISODES * pooled_hat) / (n + PRIOR_EPISODES)
    assert np.median(rho) == pytest.approx(expected, abs=0.05)
    assert bin_correlation(phi, groups, members[1], pooled, rng) is pooled  # no event
    assert np.array_equal(bin_correlation(phi, groups, members[2], pooled, rng), pooled)


def test_rare_outcomes_from_a_few_episodes_are_a_few_independent_events():
    """A bin near P(safe) 0 whose few safe windows all come from two drives holds about two
    independent events: its own correlation says so, and its bound is far wider than when
    as many safe windows are spread over forty drives."""
    rng = np.random.default_rng(0)
    eps, length = 200, 30
    groups = np.repeat(np.arange(eps), length)
    g = np.full(eps * length, 40 / (eps * length))  # calibrated: the bound is all noise
    spread = np.zeros(eps * length)
    spread[rng.choice(np.arange(0, eps * length, length) + 3, 40, replace=False)] = 1.0
    clustered = np.zeros(eps * length)
    clustered[np.flatnonzero(groups == 7)[:20]] = 1.0
    clustered[np.flatnonzero(groups == 11)[:20]] = 1.0
    wide = concali(g, clustered, 0.05, 1, 200, 1000, "valid", 0, groups).bounds[0]
    narrow = concali(g, spread, 0.05, 1, 200, 1000, "valid", 0, groups).bounds[0]
    assert wide > 2 * narrow
    # fresh draws of the clustered world (each drive mostly safe in this bin with chance
    # 0.01) land within the bound far more often than not
    covered = []
    for _ in range(40):
        fresh = np.zeros(eps * length)
        for e in rng.choice(eps, rng.binomial(eps, 0.01), replace=False):
            fresh[np.flatnonzero(groups == e)[:20]] = 1.0
        covered.append(abs(g.mean() - fresh.mean()) <= wide)
    assert np.mean(covered) >= 0.9


def test_a_bin_without_a_differing_outcome_covers_fresh_scores_not_a_coin_flip():
    """A bin where every outcome is unsafe and the calibrator says 0.006: the statistic
    |mean g - mean phi| is the bin's mean score, and whether a fresh bin's lies under the
    bound is a coin flip unless the bound allows for a fresh bin's scores moving with the
    draw of its episodes. Over fresh val and test draws it covers at the 1 - alpha level
    (a binomial tolerance on the repeats)."""
    def draw(rng):
        level = np.repeat(rng.normal(0.0056, 0.0004, 400), 5)  # an episode's score
        return np.clip(level + rng.normal(0, 0.0003, len(level)), 0, 1), \
            np.zeros(len(level)), np.repeat(np.arange(400), 5)

    repeats, covered = 40, []
    for r in range(repeats):
        rng = np.random.default_rng(r)
        gv, pv, ev = draw(rng)
        gt, pt, _ = draw(rng)
        b = concali(gv, pv, ALPHA, q=1, m=200, n=1000, method="valid", seed=r, groups=ev)
        covered.append(empirical_coverage(b, gt, pt, seed=r)["per_bin"][0])
    tol = 2.5 * math.sqrt(ALPHA * (1 - ALPHA) / repeats)
    assert np.mean(covered) >= 1 - ALPHA - tol, np.mean(covered)


def test_the_bin_count_is_the_fewest_within_tolerance_of_the_tightest():
    """Monte-Carlo noise makes the tightest count a coin toss among near-equals; the fewest
    bins within ``q_tolerance`` of it win (more episodes per bin)."""
    from safepred.calibration.postprocess import Conformal, ConformalConfig
    from safepred.errors import ConfigError

    g, y, eps = _drifting_episodes(np.random.default_rng(3), 60)
    config = ConformalConfig(m=100, n=500, q_tolerance=0.1)
    q = Conformal(config).choose_bins(g[:, None], y[:, None], eps)[0]
    widths = {k: concali(g, y, ALPHA, k, 100, 500, "valid", 0, eps).mean_bound
              for k in config.q_candidates if len(g) >= 2 * k}
    best = min(widths.values())
    assert widths[q] <= best * 1.1
    assert all(widths[k] > best * 1.1 for k in widths if k < q)
    strict = Conformal(ConformalConfig(m=100, n=500, q_tolerance=0.0)).choose_bins(
        g[:, None], y[:, None], eps)[0]
    assert widths[strict] == best and q <= strict
    with pytest.raises(ConfigError, match="q_tolerance"):
        ConformalConfig(q_tolerance=-0.1)


def test_a_bin_count_charged_for_its_spread_cannot_buy_tightness_by_pooling():
    """``q_objective: bound_and_spread`` charges each cal window its bin's bound plus the
    spread of the chances its bin pools: it takes more bins than the bound alone, whose
    windows' bins span less of P(safe), and it is the count of least cost."""
    from safepred.calibration.postprocess import Conformal, ConformalConfig, window_cost
    from safepred.errors import ConfigError

    g, y, eps = _drifting_episodes(np.random.default_rng(3), 60)
    plain = Conformal(ConformalConfig(m=100, n=500)).choose_bins(g[:, None], y[:, None], eps)
    config = ConformalConfig(m=100, n=500, q_objective="bound_and_spread")
    charged = Conformal(config).choose_bins(g[:, None], y[:, None], eps)
    assert charged[0] > plain[0]
    costs = {k: window_cost(concali(g, y, ALPHA, k, 100, 500, "valid", 0, eps), g)
             for k in config.q_candidates if len(g) >= 2 * k}
    assert charged[0] == min(costs, key=costs.get)
    spans = [concali(g, y, ALPHA, q, 100, 500, "valid", 0, eps).span(g).mean()
             for q in (plain[0], charged[0])]
    assert spans[1] < spans[0]
    with pytest.raises(ConfigError, match="q_objective"):
        ConformalConfig(q_objective="narrow")


def test_one_candidate_fixes_the_valid_bins_and_leaves_the_papers_ten():
    """``conformal.q_candidates: [2]`` (conf/donkey.yaml): the valid bounds take two bins;
    the paper's method keeps its own 10, unlike ``conformal.q`` which fixes both."""
    from safepred.calibration.postprocess import Conformal, ConformalConfig

    g, y, eps = _drifting_episodes(np.random.default_rng(3), 60)
    one = Conformal(ConformalConfig(m=100, n=500, q_candidates=[2]))
    assert one.choose_bins(g[:, None], y[:, None], eps) == [2]
    one.fit(g[:, None], y[:, None], eps)
    assert [len(b.bounds) for b in (one.bounds["valid"][0], one.bounds["paper"][0])] == [2, 10]
    both = Conformal(ConformalConfig(m=100, n=500, q=2)).fit(g[:, None], y[:, None], eps)
    assert [len(b.bounds) for b in (both.bounds["valid"][0], both.bounds["paper"][0])] == [2, 2]


def _alike_episodes(n_episodes: int, per: int, rng, shift: float = 0.0):
    eps = np.repeat(np.arange(n_episodes), per)
    chance = np.repeat(rng.uniform(0, 1, n_episodes), per)  # windows of an episode alike
    phi = (rng.random(len(eps)) < np.clip(chance - shift, 0, 1)).astype(float)
    return chance, phi, eps


def test_bin_report_tells_a_covered_bin_from_a_miss_within_and_beyond_the_tests_noise():
    from safepred.calibration.conformal import bin_report

    rng = np.random.default_rng(0)
    g, phi, eps = _alike_episodes(400, 20, rng)
    bounds = concali(g, phi, q=4, m=100, n=500, groups=eps)
    # a calibrated test split of as many episodes: nearly every bin covered
    rows = bin_report(bounds, *_alike_episodes(400, 20, rng))
    assert [r["bin"] for r in rows] == [0, 1, 2, 3]
    assert sum(r["verdict"] == "covered" for r in rows) >= 3
    assert all(r["gap_low"] <= r["gap"] <= r["gap_high"] for r in rows)
    assert all(r["test_episodes"] <= 400 and r["val_episodes"] > 0 for r in rows)
    # chances 0.3 too high everywhere: beyond any test split's noise
    rows = bin_report(bounds, *_alike_episodes(400, 20, rng, shift=0.3))
    assert all(r["verdict"] == "missed_beyond_noise" for r in rows)
    # a test split of 6 episodes with chances 0.08 too high: missed, but within its noise
    g6, phi6, eps6 = _alike_episodes(6, 20, np.random.default_rng(3), shift=0.08)
    verdicts = {r["verdict"] for r in bin_report(bounds, g6, phi6, eps6)}
    assert "missed_within_noise" in verdicts and "missed_beyond_noise" not in verdicts
    # a bin no test window falls in
    assert bin_report(bounds, np.full(5, 0.01), np.zeros(5), np.arange(5))[-1]["verdict"] \
        == "empty"


def test_bins_whose_rare_outcome_few_episodes_show_are_merged_until_enough_do():
    from safepred.calibration.conformal import merge_rare_bins, rare_episodes

    rng = np.random.default_rng(0)
    eps = np.repeat(np.arange(300), 20)
    # near-certain failure below 0.05: a safe outcome there in 3 episodes only
    g = np.concatenate([rng.uniform(0, 0.05, 3000), rng.uniform(0.05, 1, 3000)])
    phi = (rng.random(6000) < g).astype(float)
    phi[:3000] = 0
    phi[[5, 25, 45]] = 1  # episodes 0, 1 and 2
    plain = concali(g, phi, q=8, m=100, n=500, groups=eps, min_episodes=0)
    merged = concali(g, phi, q=8, m=100, n=500, groups=eps, min_episodes=10)
    assert len(merged.bounds) < len(plain.bounds)
    # the default merges only bins whose rarer outcome one or two episodes show
    default = concali(g, phi, q=8, m=100, n=500, groups=eps)
    assert len(merged.bounds) <= len(default.bounds) < len(plain.bounds)
    assert all(rare_episodes(phi, eps, np.flatnonzero(default.bin_of(g) == j)) >= 3
               for j in range(len(default.bounds)))
    edges, members = adaptive_bins(g, 8)
    edges, members = merge_rare_bins(g, phi, eps, edges, members, 10)
    assert all(rare_episodes(phi, eps, i) >= 10 for i in members)
    assert sum(len(i) for i in members) == len(g) and len(edges) == len(members) + 1
    assert np.all(np.diff(edges) > 0)
    # every bin keeps the windows whose scores lie between its edges
    b = concali(g, phi, q=8, m=100, n=500, groups=eps, min_episodes=10)
    assert np.allclose(b.edges, edges)
    assert sum(b.bin_counts) == len(g)
    # without groups (or 0) nothing is merged
    assert len(concali(g, phi, q=8, m=100, n=500, min_episodes=10).bounds) == \
        len(plain.bounds)


def _locally_miscalibrated(rng, n_eps, length=60):
    """Episodes whose served chance is right on average over wide bins and wrong by 0.12
    within them: the true rate is g + 0.12 sin(2 pi g / 0.5), which averages out over
    [0, 0.5] and [0.5, 1] but not over a tenth of P(safe)."""
    start = rng.uniform(0.05, 0.95, n_eps)
    g = np.clip(np.repeat(start, length) + rng.normal(0, 0.02, n_eps * length), 0, 1)
    p = np.clip(g + 0.12 * np.sin(4 * np.pi * g), 0, 1)
    return g, (rng.random(len(g)) < p).astype(float), np.repeat(np.arange(n_eps), length), p


def test_capped_bins_span_at_most_the_cap_and_keep_every_window_in_its_bin():
    """``max_span`` cuts the valid method's wide bins into equal-width pieces: no bin spans
    more than the cap unless the rare-outcome merge joined it, each fitted window lies in
    the bin ``bin_of`` serves it, and the paper's method is left as written."""
    from safepred.calibration.postprocess import ConformalConfig
    from safepred.errors import ConfigError

    g, y, eps, _ = _locally_miscalibrated(np.random.default_rng(0), 200)
    b = concali(g, y, q=2, m=100, n=500, groups=eps, max_span=0.2, min_episodes=0)
    assert np.diff(b.edges).max() <= 0.2 + 1e-12 and len(b.bounds) >= 5
    assert np.array_equal(np.bincount(b.bin_of(g), minlength=len(b.bounds)), b.bin_counts)
    paper = concali(g, y, q=2, m=100, n=500, method="paper", max_span=0.2)
    assert len(paper.bounds) == 2
    # a cap that leaves a piece with no window: the piece joins its neighbour
    sparse = np.concatenate([np.full(50, 0.05), np.full(50, 0.95)])
    capped = concali(sparse, (sparse > 0.5).astype(float), q=1, m=50, n=100, max_span=0.1)
    assert np.array_equal(np.bincount(capped.bin_of(sparse)), capped.bin_counts)
    assert capped.bin_counts.min() > 0 and capped.edges[0] == 0 and capped.edges[-1] == 1
    with pytest.raises(ConfigError, match="max_span"):
        ConformalConfig(max_span=1.5)


def test_capped_bins_cover_each_band_of_p_safe_over_repeated_draws():
    """Two wide bins hold on average and miss a band of P(safe) where the chance is wrong
    locally; bins capped at the bands' width cover the true rate of every band over
    repeated draws of val (a binomial tolerance on the draws), judged on a population
    nothing was fitted on. (A cap covers bands only where the chance's error varies
    slowly on the cap's scale: what the audit measures on real pools.)"""
    rng = np.random.default_rng(5)
    gp, _, _, pp = _locally_miscalibrated(rng, 3000, 20)  # the population, its true rates
    band = np.minimum((gp * 10).astype(int), 9)
    draws, misses = 40, {None: np.zeros(10), 0.1: np.zeros(10)}
    for r in range(draws):
        g, y, eps, _ = _locally_miscalibrated(rng, 300)
        for cap in misses:
            b = concali(g, y, ALPHA, 2, 100, 500, "valid", r, eps, 0, cap)
            served = b.bounds[b.bin_of(gp)]
            for q in range(10):
                sel = band == q
                misses[cap][q] += abs(gp[sel].mean() - pp[sel].mean()) > served[sel].mean()
    tol = ALPHA + 2.5 * np.sqrt(ALPHA * (1 - ALPHA) / draws)
    assert (misses[None] / draws).max() > 0.5  # pooled: some band is missed nearly always
    assert (misses[0.1] / draws).max() <= tol, misses[0.1] / draws
