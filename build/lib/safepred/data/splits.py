"""Splits by independent units: whole episodes, or gapped blocks of a long recording.

Five splits, each with one job: ``train`` fits the weights, ``stop`` drives early stopping
and checkpoint choice, ``cal`` fits and chooses calibrators, ``val`` fits the conformal
bounds (and nothing else), ``test`` is only reported.

A unit is a whole episode, or a block of ``block_length`` steps of a long one (a real
donkeycar session is often one long drive). A window belongs to the unit its last step is
in, and is kept only when every frame and label step it reads (steps i-m+1..i+max k) lies
in its own split; the first ``window + max(horizons)`` steps after a block of another
split are left out, so no frame or label step is shared and windows of different splits
are at least that far apart. Episodes recorded for evaluation (``role: eval`` in their
meta, see ``collect.eval_episodes``) go to cal / val / test, training episodes to train /
stop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from safepred.errors import DataError

SPLITS = ("train", "stop", "cal", "val", "test")
#: units below which whole episodes are cut into blocks
MIN_UNITS = 20


@dataclass(frozen=True)
class Unit:
    """Steps ``start..stop-1`` of episode ``episode``; ``role`` from the episode's meta."""

    episode: int
    start: int
    stop: int
    role: str = "any"


def make_units(lengths: list[int], gap: int, block_length: int | None = None,
               roles: list[str] | None = None) -> list[Unit]:
    """Episodes as units, cut into blocks of ``block_length`` (``None``: only when there are
    fewer than ``MIN_UNITS`` episodes, with blocks long enough to keep most windows).

    Raises:
        DataError: the data cannot fill the five splits (saying how many steps would).
    """
    roles = roles or ["any"] * len(lengths)
    total = int(sum(lengths))
    if block_length is None and len(lengths) < MIN_UNITS:
        # blocks of at least 4 gaps, so a gap costs at most a quarter of a block
        block_length = max(4 * gap, math.ceil(total / (2 * MIN_UNITS)))
    if block_length is not None and block_length < gap + 1:
        raise DataError(f"data.block_length {block_length} must exceed window + max horizon "
                        f"({gap}): a block must hold at least one window and its labels")
    units = []
    for e, (t, role) in enumerate(zip(lengths, roles, strict=True)):
        if block_length is None or t < 2 * block_length:
            units.append(Unit(e, 0, t, role))
            continue
        n = t // block_length  # the last block takes the remainder
        cuts = [i * block_length for i in range(n)] + [t]
        units += [Unit(e, a, b, role) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
    if len(units) < len(SPLITS):
        need = len(SPLITS) * 4 * gap
        raise DataError(
            f"the data cannot fill the {len(SPLITS)} splits ({', '.join(SPLITS)}): "
            f"{len(lengths)} episode(s) of {total} steps in all make {len(units)} unit(s); "
            f"with window + max horizon = {gap}, at least {need} steps (recorded frames) "
            "are needed, in any number of episodes; record more, or shorten the horizons"
        )
    return units


def _assign(n: int, fractions: np.ndarray, rng) -> np.ndarray:
    """Split ids 0..len(fractions)-1 for n units, each split at least one unit."""
    f = fractions / fractions.sum()
    counts = np.maximum(1, np.floor(f * n).astype(int))
    counts[0] = n - counts[1:].sum()
    if counts[0] < 1:
        raise DataError(f"{n} units cannot give each of {len(f)} splits one")
    return rng.permutation(np.repeat(np.arange(len(f)), counts))


def assign_splits(units: list[Unit], fractions: tuple[float, float, float, float],
                  stop_fraction: float, seed: int) -> np.ndarray:
    """The split (index into ``SPLITS``) of each unit.

    ``fractions`` are train / cal / val / test; ``stop_fraction`` of the train units are
    held out for early stopping. When some units are evaluation episodes, training units
    fill train / stop and evaluation units fill cal / val / test by ``fractions[1:]``.
    """
    if len(fractions) != 4 or min(fractions) <= 0:
        raise DataError(f"data.splits must be 4 positive numbers (train, cal, val, test), "
                        f"got {list(fractions)}")
    if not 0 < stop_fraction < 1:
        raise DataError(f"data.stop_fraction must be in (0, 1), got {stop_fraction}")
    rng = np.random.default_rng(seed)
    out = np.empty(len(units), int)
    roles = np.array([u.role for u in units])
    f = np.asarray(fractions, float)
    if (roles == "eval").any():
        ev, tr = np.flatnonzero(roles == "eval"), np.flatnonzero(roles != "eval")
        if len(ev) < 3 or len(tr) < 2:
            raise DataError(f"{len(tr)} training and {len(ev)} evaluation units: need at "
                            "least 2 and 3 (collect.episodes, collect.eval_episodes)")
        out[tr] = _assign(len(tr), np.array([1 - stop_fraction, stop_fraction]), rng)
        out[ev] = 2 + _assign(len(ev), f[1:], rng)
        return out
    four = _assign(len(units), f, rng)  # 0 train, 1 cal, 2 val, 3 test
    out[:] = four + 1
    train = np.flatnonzero(four == 0)
    if len(train) < 2:
        raise DataError(f"{len(units)} units leave {len(train)} for training: need 2 "
                        "(train and stop); collect more episodes")
    n_stop = min(len(train) - 1, max(1, round(stop_fraction * len(train))))
    stop = rng.choice(train, n_stop, replace=False)
    out[train] = 0
    out[stop] = 1
    return out


def step_splits(lengths: list[int], units: list[Unit], unit_split: np.ndarray, gap: int
                ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per episode, the split of every step (-1 in a gap) and its unit index."""
    split = [np.full(t, -1, int) for t in lengths]
    unit = [np.full(t, -1, int) for t in lengths]
    prev: dict[int, int] = {}
    for u, (spec, s) in enumerate(zip(units, unit_split, strict=True)):
        start = spec.start
        before = prev.get(spec.episode)
        if before is not None and before != s:
            start = min(spec.stop, spec.start + gap)  # gap after a block of another split
        split[spec.episode][start:spec.stop] = s
        unit[spec.episode][spec.start:spec.stop] = u
        prev[spec.episode] = int(s)
    return split, unit


def window_splits(episode: np.ndarray, end: np.ndarray, window: int, kmax: int,
                  split: list[np.ndarray], unit: list[np.ndarray]
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Split (-1: dropped) and unit of each window: kept iff every frame and label step it
    reads, i-m+1..min(i+kmax, T-1), is in one split."""
    out_split = np.full(len(end), -1, int)
    out_unit = np.full(len(end), -1, int)
    for e in np.unique(episode):
        sel = np.flatnonzero(episode == e)
        s = split[e]
        # runs of equal split: a footprint is inside one split iff it is inside one run
        run = np.concatenate([[0], np.cumsum(s[1:] != s[:-1])])
        lo = end[sel] - window + 1
        hi = np.minimum(end[sel] + kmax, len(s) - 1)
        ok = (run[lo] == run[hi]) & (s[lo] >= 0)
        out_split[sel[ok]] = s[end[sel[ok]]]
        out_unit[sel[ok]] = unit[e][end[sel[ok]]]
    return out_split, out_unit
