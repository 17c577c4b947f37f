"""Conformal bounds on calibrated safety chances (the paper's ConCali), and a valid variant.

Adaptive binning: the val scores are cut into ``Q`` equal-count bins; in each bin ``M``
resamples of ``N`` with replacement give non-conformity scores delta = |mean g - mean phi|,
and the bound c_j is the ceil((M+1)(1-alpha))-th smallest delta. A new prediction g
falling in bin j gets the interval [g - c_j, g + c_j].

``method="paper"`` is that algorithm as written. Its guarantee is relative to the val
bins themselves: a fresh bin's mean also carries the sampling error of the val bin's own
mean, which the bootstrap never sees, so it under-covers fresh data when bins are small.
``method="valid"`` (the default) draws, per resample, the bin's true chance from its
posterior given the val bin (Jeffreys Beta), then a fresh bin of the val bin's size from
that chance, then the N-sample resample of it: the deltas are those of a fresh test bin,
so the bound covers fresh data of at least the val bin's size. When the samples come in
correlated groups (windows of the same episode), the bin's size is replaced by the number
of independent samples it is worth (its effective size, from the within-episode
correlation: pooled over bins, and raised towards a bin's own where that is higher,
``bin_correlation``), since the episodes, not the windows, are the independent draws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

Method = Literal["paper", "valid"]


@dataclass
class ConformalBounds:
    """Per-bin bounds c_j over the bin edges of the calibrated score."""

    edges: np.ndarray  # (Q+1,), edges[0] = 0, edges[-1] = 1
    bounds: np.ndarray  # (Q,)
    alpha: float
    method: str
    n_resamples: int
    resample_size: int
    bin_counts: np.ndarray = field(default_factory=lambda: np.zeros(0))
    bin_groups: np.ndarray = field(default_factory=lambda: np.zeros(0))  # episodes per bin

    def bin_of(self, g: np.ndarray) -> np.ndarray:
        """The bin index of each score."""
        return np.clip(np.searchsorted(self.edges, g, side="right") - 1, 0, len(self.bounds) - 1)

    def interval(self, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[g - c_j, g + c_j], clipped to [0, 1]."""
        g = np.asarray(g, float)
        c = self.bounds[self.bin_of(g)]
        return np.clip(g - c, 0, 1), np.clip(g + c, 0, 1)

    @property
    def mean_bound(self) -> float:
        return float(np.mean(self.bounds))

    def span(self, g: np.ndarray) -> np.ndarray:
        """The width in P(safe) of each score's bin: what its interval speaks of (the
        guarantee is of the bin's windows on average, not of this window alone)."""
        return np.diff(self.edges)[self.bin_of(np.asarray(g, float))]

    def state(self) -> dict:
        """Plain arrays and numbers (what a weights-only file may hold)."""
        return {"edges": np.asarray(self.edges), "bounds": np.asarray(self.bounds),
                "alpha": float(self.alpha), "method": str(self.method),
                "n_resamples": int(self.n_resamples), "resample_size": int(self.resample_size),
                "bin_counts": np.asarray(self.bin_counts),
                "bin_groups": np.asarray(self.bin_groups)}

    @classmethod
    def from_state(cls, state: dict) -> ConformalBounds:
        arrays = {k: np.asarray(state[k], float) for k in ("edges", "bounds", "bin_counts",
                                                              "bin_groups")}
        return cls(alpha=float(state["alpha"]), method=str(state["method"]),
                   n_resamples=int(state["n_resamples"]),
                   resample_size=int(state["resample_size"]), **arrays)

    def table(self) -> list[dict[str, float]]:
        """Rows of the bounds table (for logging)."""
        return [{"bin": j, "lower_edge": float(self.edges[j]),
                 "upper_edge": float(self.edges[j + 1]),
                 "count": int(self.bin_counts[j]) if len(self.bin_counts) else -1,
                 "episodes": int(self.bin_groups[j]) if len(self.bin_groups) else -1,
                 "bound": float(self.bounds[j])} for j in range(len(self.bounds))]


def adaptive_bins(g: np.ndarray, q: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """At most Q equal-count bins of the sorted scores: (edges, index arrays).

    A cut never splits tied scores (calibrators such as isotonic regression and histogram
    binning map many samples to one value): it moves to the nearer end of the tie, and cuts
    that meet are merged, so a new score lands in the bin its equals were fitted in.
    """
    n = len(g)
    order = np.argsort(g, kind="stable")
    size = n // q
    if size < 1:
        raise ValueError(f"{n} samples cannot fill {q} bins")
    s = g[order]
    cuts = set()
    for j in range(1, q):
        pos = j * size
        lo = int(np.searchsorted(s, s[pos], "left"))
        hi = int(np.searchsorted(s, s[pos], "right"))
        cut = lo if pos - lo <= hi - pos else hi
        if 0 < cut < n:
            cuts.add(cut)
    bounds = [0, *sorted(cuts), n]
    groups = [order[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    inner = [(s[c - 1] + s[c]) / 2 for c in bounds[1:-1]]
    return np.concatenate([[0.0], inner, [1.0]]), groups


def cap_span(g: np.ndarray, edges: np.ndarray, members: list[np.ndarray], max_span: float
             ) -> tuple[np.ndarray, list[np.ndarray]]:
    """Each bin wider than ``max_span`` in P(safe) cut into the fewest equal-width pieces
    that are not: equal-count bins are wide where windows are sparse (the middle of the
    range), and a bin of [0, 0.55] speaks for windows at 0.05 and at 0.5 alike. A piece
    that no window falls in joins the next one (its bound would have nothing to stand
    on); a cut never splits tied scores, as it lies strictly between two values."""
    if not max_span or max_span <= 0:
        return edges, members
    new_edges, new_members = [float(edges[0])], []
    for lo, hi, idx in zip(edges[:-1], edges[1:], members, strict=True):
        pieces = math.ceil((hi - lo) / max_span - 1e-9)
        cuts = lo + (hi - lo) * np.arange(1, pieces) / pieces
        which = np.searchsorted(cuts, g[idx], side="right")
        start = len(new_members)
        for p in range(pieces):
            part = idx[which == p]
            if len(part):
                new_members.append(part)
                new_edges.append(float(cuts[p]) if p < pieces - 1 else float(hi))
            elif p == pieces - 1 and len(new_members) > start:
                new_edges[-1] = float(hi)  # an empty last piece: the previous one runs on
        if len(new_members) == start:  # no window at all (not from adaptive_bins)
            new_members.append(idx)
            new_edges.append(float(hi))
    return np.asarray(new_edges), new_members


def _rare_is_safe(phi: np.ndarray, idx: np.ndarray) -> bool:
    """Whether safe is a bin's rarer outcome (a bin of mostly unsafe windows)."""
    return bool((phi[idx] > 0.5).mean() < 0.5)


def _episodes_showing(phi: np.ndarray, groups: np.ndarray, idx: np.ndarray,
                      safe: bool) -> int:
    """How many episodes have a window of outcome ``safe`` among the windows ``idx``."""
    return int(len(np.unique(groups[idx][(phi[idx] > 0.5) == safe])))


def rare_episodes(phi: np.ndarray, groups: np.ndarray, idx: np.ndarray) -> int:
    """How many episodes show a bin's rarer outcome (safe in a bin of mostly unsafe
    windows, unsafe in one of mostly safe windows)."""
    return _episodes_showing(phi, groups, idx, _rare_is_safe(phi, idx))


#: the fewest val episodes that must show a bin's rarer outcome before the valid method
#: keeps the bin (``merge_rare_bins``): a rate seen in one or two episodes is known only as
#: well as those episodes
MIN_EPISODES = 3


def merge_rare_bins(g: np.ndarray, phi: np.ndarray, groups: np.ndarray, edges: np.ndarray,
                    members: list[np.ndarray], min_episodes: int
                    ) -> tuple[np.ndarray, list[np.ndarray]]:
    """Adjacent bins merged until each has at least ``min_episodes`` episodes showing its
    rarer outcome (or one bin is left): a bin whose rare outcome comes from a handful of
    episodes knows its rate only as well as those few episodes, and one val draw with a
    fifth of the usual rate would set its bound. The bin with the fewest such episodes goes
    first, into the neighbour with more episodes of that outcome."""
    edges, members = list(edges), list(members)
    while len(members) > 1:
        rare = [rare_episodes(phi, groups, i) for i in members]
        j = int(np.argmin(rare))
        if rare[j] >= min_episodes:
            break
        want = _rare_is_safe(phi, members[j])
        nbrs = [i for i in (j - 1, j + 1) if 0 <= i < len(members)]
        other = max(nbrs, key=lambda i: _episodes_showing(phi, groups, members[i], want))
        lo, hi = min(j, other), max(j, other)
        members[lo:hi + 1] = [np.concatenate([members[lo], members[hi]])]
        del edges[hi]
    return np.asarray(edges), members


def _quantile_rank(m: int, alpha: float) -> int:
    return math.ceil((m + 1) * (1 - alpha))


METHODS = ("valid", "paper")


def check_settings(alpha: float, q: int, m: int, n: int, methods) -> None:
    """Reject conformal settings that would give meaningless bounds.

    Raises:
        ValueError: alpha outside (0, 1), q, m or n below 1, or an unknown method.
    """
    if not 0 < alpha < 1:
        raise ValueError(f"conformal alpha must be in (0, 1), got {alpha}")
    for name, value in (("q", q), ("m", m), ("n", n)):
        if int(value) != value or value < 1:
            raise ValueError(f"conformal {name} must be an integer >= 1, got {value}")
    methods = list(methods)
    bad = [x for x in methods if x not in METHODS]
    if not methods or bad:
        raise ValueError(f"conformal methods must be a non-empty list from {list(METHODS)}, "
                         f"got {methods}")


def concali(g: np.ndarray, phi: np.ndarray, alpha: float = 0.05, q: int = 10, m: int = 200,
            n: int = 1000, method: Method = "valid", seed: int = 0,
            groups: np.ndarray | None = None, min_episodes: int = MIN_EPISODES,
            max_span: float | None = None) -> ConformalBounds:
    """Fit per-bin bounds on the val split (all bins and resamples vectorised).

    Args:
        g: calibrated P(safe) on the val split.
        phi: the val labels (1 safe).
        alpha: miscoverage; q: bins; m: resamples per bin; n: resample size.
        method: ``paper`` or ``valid`` (see the module docstring).
        groups: the episode of each sample. Windows of one episode are correlated, so a
            bin's mean is uncertain by episode, not by window: with ``groups`` the valid
            method uses the bin's effective size (``_effective_sizes``) in place of its
            window count.
        min_episodes: with ``groups``, the valid method merges adjacent bins until each
            holds this many episodes showing its rarer outcome (``merge_rare_bins``).
        max_span: the valid method cuts bins wider than this in P(safe) (``cap_span``),
            before the rare-outcome merge, which may widen a bin again.
    """
    g = np.asarray(g, float)
    phi = np.asarray(phi, float)
    if g.shape != phi.shape or g.ndim != 1:
        raise ValueError("g and phi must be 1-D arrays of the same length")
    if not np.isfinite(g).all():
        raise ValueError("calibrated scores contain NaN or inf")
    check_settings(alpha, q, m, n, (method,))
    rng = np.random.default_rng(seed)
    edges, members = adaptive_bins(g, q)
    if method == "valid":
        edges, members = cap_span(g, edges, members, max_span)
    groups = None if groups is None else np.asarray(groups)
    if method == "valid" and groups is not None and min_episodes > 0:
        edges, members = merge_rare_bins(g, phi, groups, edges, members, min_episodes)
    rank = _quantile_rank(m, alpha)
    bounds = np.empty(len(members))
    correlated = method == "valid" and groups is not None
    if correlated:
        pooled = pooled_correlation(phi, groups, members, m, rng)[1]
    for j, idx in enumerate(members):
        if correlated:
            rho = bin_correlation(phi, groups, idx, pooled, rng)
        gj, pj = g[idx], phi[idx]
        draws = rng.integers(0, len(idx), (m, n))
        g_mean = gj[draws].mean(1)
        if method == "paper":
            p_mean = pj[draws].mean(1)
        elif method == "valid":
            # a fresh bin's scores are fresh windows too: its mean score moves with the
            # draw of its episodes (where few windows reach the bin's edge, or none of its
            # outcomes differ, that movement is all that stands between the bound and a
            # coin flip)
            offsets = fresh_offsets(gj, None if groups is None else groups[idx], 2 * m, rng)
            g_mean += offsets[:m] + offsets[m:]  # val's draw, then the fresh bin's
            size = effective_sizes(groups, idx, rho) if correlated \
                else np.full(m, float(len(idx)))
            k = pj.mean() * size
            chance = rng.beta(k + 0.5, size - k + 0.5)
            whole = np.maximum(1, np.round(size)).astype(np.int64)
            fresh = rng.binomial(whole, chance) / whole  # a fresh bin's mean of its size
            p_mean = rng.binomial(n, fresh) / n
        else:
            raise ValueError(f"method must be 'paper' or 'valid', got {method!r}")
        delta = np.sort(np.abs(g_mean - p_mean))
        bounds[j] = delta[rank - 1] if rank <= m else 1.0
    counts = np.array([len(i) for i in members])
    n_groups = np.array([len(np.unique(groups[i])) for i in members]) \
        if groups is not None else np.zeros(0)
    return ConformalBounds(edges, bounds, alpha, method, m, n, counts, n_groups)


def pooled_correlation(phi: np.ndarray, groups: np.ndarray, members: list[np.ndarray],
                       m: int, rng) -> tuple[float, np.ndarray]:
    """The within-episode correlation of outcomes, pooled over all bins: its estimate and
    ``m`` episode-bootstrap draws of it.

    In bin b an episode with n_e windows adds n_e p_b (1 - p_b) (1 + (n_e - 1) rho) to the
    variance of the bin's outcome sum, so the squared deviations of the episodes' sums from
    their expectations estimate rho from every bin at once (a moment estimator of the
    intraclass correlation): a bin of few episodes, or with no event at all, borrows the
    correlation the other bins show instead of guessing its own. The draws resample whole
    episodes, the independent units. No bin with an event at all: nothing is known, rho = 1.
    """
    _, inv = np.unique(groups, return_inverse=True)
    c, q = int(inv.max()) + 1, len(members)
    counts, sums = np.zeros((c, q)), np.zeros((c, q))
    for j, idx in enumerate(members):
        counts[:, j] = np.bincount(inv[idx], minlength=c)
        sums[:, j] = np.bincount(inv[idx], weights=phi[idx], minlength=c)
    weights = np.vstack([np.ones(c), rng.multinomial(c, np.full(c, 1 / c), m)])  # (1+m, c)
    n_b = weights @ counts
    p_b = (weights @ sums) / np.maximum(n_b, 1)
    dev = np.einsum("re,ejr->rj", weights, (sums[..., None] - counts[..., None]
                                            * p_b.T[None]) ** 2)
    present = weights @ (counts > 0)
    dev *= present / np.maximum(present - 1, 1)  # the bin mean is estimated
    pq = p_b * (1 - p_b)
    iid = (pq * n_b).sum(1)
    pairs = (pq * (weights @ (counts * (counts - 1)))).sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = np.where(pairs > 0, (dev.sum(1) - iid) / pairs, np.where(iid > 0, 0.0, 1.0))
    rho = np.clip(rho, 0.0, 1.0)
    return float(rho[0]), rho[1:]


#: how many episodes of evidence the pooled correlation counts as, when a bin's own
#: correlation is shrunk towards it
PRIOR_EPISODES = 20


def bin_correlation(phi: np.ndarray, groups: np.ndarray, idx: np.ndarray,
                    pooled: np.ndarray, rng) -> np.ndarray:
    """Draws of one bin's within-episode correlation: its own estimate shrunk towards the
    pooled one (weights: the bin's episodes against ``PRIOR_EPISODES``), never below the
    pooled one. Correlation differs between bins (windows of drives heading for a failure
    are far more alike than those of safe cruising: 0.9 against 0.3 on Donkey), and a bin
    given the pooled value where its own is higher gets too narrow a bound; a bin of few
    episodes, or without an event, has no estimate of its own worth the name and keeps the
    pooled draws, as do those whose own estimate is lower."""
    pj = phi[idx]
    episodes = len(np.unique(groups[idx]))
    if episodes < 2 or pj.min() == pj.max():
        return pooled
    own = pooled_correlation(phi, groups, [idx], len(pooled), rng)[1]
    shrunk = (episodes * own + PRIOR_EPISODES * pooled) / (episodes + PRIOR_EPISODES)
    return np.maximum(pooled, shrunk)


def fresh_offsets(g: np.ndarray, groups: np.ndarray | None, m: int, rng) -> np.ndarray:
    """``m`` draws of how far a fresh bin's mean score lies from this bin's: the bin's
    episodes (its windows, without groups) resampled with replacement, the independent
    units, as a fresh set of episodes would bring them."""
    if groups is None:
        groups = np.arange(len(g))
    _, inv = np.unique(groups, return_inverse=True)
    c = int(inv.max()) + 1
    counts = np.bincount(inv, minlength=c).astype(float)
    sums = np.bincount(inv, weights=g, minlength=c)
    drawn = rng.integers(0, c, (m, c))  # each resample's episodes (a gather, not a
    # multinomial per resample: that is 100x slower for bins of thousands of windows)
    return sums[drawn].sum(1) / counts[drawn].sum(1) - g.mean()


def effective_sizes(groups: np.ndarray, idx: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """The number of independent samples a bin of correlated windows is worth, for each
    correlation in ``rho``: n^2 / sum_e n_e (1 + (n_e - 1) rho), between n^2 / sum n_e^2
    (windows of an episode all alike) and n (independent)."""
    _, per_episode = np.unique(np.asarray(groups)[idx], return_counts=True)
    n = float(per_episode.sum())
    pairs = float((per_episode * (per_episode - 1.0)).sum())
    return n * n / (n + np.asarray(rho, float) * pairs)


def empirical_coverage(bounds: ConformalBounds, g: np.ndarray, phi: np.ndarray,
                       seed: int = 1) -> dict[str, float | np.ndarray]:
    """Coverage on test: per val bin, resample the test samples falling in it the same way
    (M of N) and count |mean g - mean phi| <= c_j. Returns overall and per-bin coverage."""
    g = np.asarray(g, float)
    phi = np.asarray(phi, float)
    rng = np.random.default_rng(seed)
    bins = bounds.bin_of(g)
    per_bin = np.full(len(bounds.bounds), np.nan)
    covered, total = 0, 0
    for j in range(len(bounds.bounds)):
        idx = np.flatnonzero(bins == j)
        if len(idx) == 0:
            continue
        draws = rng.integers(0, len(idx), (bounds.n_resamples, bounds.resample_size))
        delta = np.abs(g[idx][draws].mean(1) - phi[idx][draws].mean(1))
        ok = delta <= bounds.bounds[j]
        per_bin[j] = ok.mean()
        covered += ok.sum()
        total += ok.size
    return {"coverage": covered / total if total else float("nan"), "per_bin": per_bin}


def resplit_coverage(g: np.ndarray, phi: np.ndarray, groups: np.ndarray, alpha: float = 0.05,
                     q: int = 10, m: int = 200, n: int = 1000, method: Method = "valid",
                     repeats: int = 20, seed: int = 0,
                     min_episodes: int = MIN_EPISODES, max_span: float | None = None
                     ) -> dict[str, float]:
    """Coverage over random re-splits of held-out episodes (not one split).

    A bound holds with probability 1 - alpha over the draw of both the fitting and the test
    data; one fixed split gives one draw of that, and with a few episodes per bin its
    coverage is close to 0 or 1 bin by bin. Here the episodes are split in halves
    ``repeats`` times: bounds fitted on one half, coverage measured on the other.

    Returns:
        ``coverage`` (mean over re-splits), ``coverage_q10`` (10 % quantile over re-splits)
        and ``mean_bound``.
    """
    g, phi, groups = np.asarray(g, float), np.asarray(phi, float), np.asarray(groups)
    episodes = np.unique(groups)
    if len(episodes) < 4:
        raise ValueError(f"{len(episodes)} episodes are too few to re-split (need >= 4)")
    rng = np.random.default_rng(seed)
    covs, widths = [], []
    for r in range(repeats):
        fit = np.isin(groups, rng.permutation(episodes)[: len(episodes) // 2])
        qq = max(1, min(q, int(fit.sum()) // 2))
        b = concali(g[fit], phi[fit], alpha, qq, m, n, method, seed + r, groups[fit],
                    min_episodes, max_span)
        cov = empirical_coverage(b, g[~fit], phi[~fit], seed + 1000 + r)["coverage"]
        covs.append(cov)
        widths.append(b.mean_bound)
    covs = np.asarray(covs, float)
    return {"coverage": float(np.nanmean(covs)),
            "coverage_q10": float(np.nanquantile(covs, 0.1)),
            "mean_bound": float(np.mean(widths))}


#: a bin's test verdict: its gap within the bound, or outside it but not beyond what the
#: test split's own episode noise allows, or outside it beyond that noise
VERDICTS = ("covered", "missed_within_noise", "missed_beyond_noise")


#: the fewest test episodes in a bin whose bootstrap may call a miss beyond noise
MIN_TEST_EPISODES = 10


def bin_report(bounds: ConformalBounds, g: np.ndarray, phi: np.ndarray,
               groups: np.ndarray | None, level: float = 0.95, draws: int = 1000,
               seed: int = 0) -> list[dict[str, float | str]]:
    """Per val bin, what a test split says about its bound: the test windows and episodes
    falling in it, their mean calibrated chance and safe rate, the gap (chance - rate), its
    ``level`` episode-bootstrap interval (episodes, not windows, are the test split's
    independent draws), the bound and a verdict (``VERDICTS``): ``covered`` when |gap| <=
    bound; ``missed_within_noise`` when not, but the interval still reaches [-bound, bound]
    (a test split of this many episodes cannot tell the miss from its own luck);
    ``missed_beyond_noise`` when the whole interval lies outside it and at least
    ``MIN_TEST_EPISODES`` test episodes fall in the bin (the bootstrap of a handful of
    episodes knows nothing of the draws it never saw: one episode's interval has no width).
    A bin with no test window gets the verdict ``empty``."""
    g, phi = np.asarray(g, float), np.asarray(phi, float)
    groups = np.arange(len(g)) if groups is None else np.asarray(groups)
    rng = np.random.default_rng(seed)
    bins = bounds.bin_of(g)
    rows = []
    for j, c in enumerate(bounds.bounds):
        idx = np.flatnonzero(bins == j)
        row: dict[str, float | str] = {
            "bin": j, "lower_edge": float(bounds.edges[j]),
            "upper_edge": float(bounds.edges[j + 1]), "bound": float(c),
            "val_windows": int(bounds.bin_counts[j]) if len(bounds.bin_counts) else -1,
            "val_episodes": int(bounds.bin_groups[j]) if len(bounds.bin_groups) else -1,
            "test_windows": len(idx)}
        if not len(idx):
            rows.append({**row, "test_episodes": 0, "verdict": "empty"})
            continue
        _, inv = np.unique(groups[idx], return_inverse=True)
        e = int(inv.max()) + 1
        counts = np.bincount(inv, minlength=e).astype(float)
        gap_sums = np.bincount(inv, weights=g[idx] - phi[idx], minlength=e)
        gap = float(gap_sums.sum() / counts.sum())
        w = rng.multinomial(e, np.full(e, 1 / e), draws)  # episode-bootstrap weights
        boot = (w @ gap_sums) / np.maximum(w @ counts, 1)
        lo, hi = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2])
        if abs(gap) <= c:
            verdict = "covered"
        elif (hi < -c or lo > c) and e >= MIN_TEST_EPISODES:
            verdict = "missed_beyond_noise"
        else:
            verdict = "missed_within_noise"
        rows.append({**row, "test_episodes": e, "chance": float(g[idx].mean()),
                     "safe_rate": float(phi[idx].mean()), "gap": gap,
                     "gap_low": float(lo), "gap_high": float(hi), "verdict": verdict})
    return rows
