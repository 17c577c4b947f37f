"""Windows of m consecutive (image, action) pairs with safety labels at horizons k.

A window ending at step i of an episode covers steps i-m+1..i; its label at horizon k is
phi(x_{i+k}) (``label="at"``, the paper's problem) or "safe at every step i..i+k"
(``label="through"``, the conference code's variant). Windows never cross episodes.

How an episode ended decides the labels whose horizon passes its last step T-1:

* ``failure`` (the robot violated the property and the episode stopped) is absorbing:
  every later step counts as unsafe, so those labels are 0 and known.
* any other end (``time_limit``, ``end_of_recording``, ``terminated`` without failure)
  censors: such a label is unknown and masked for that horizon only ("through" labels
  stay known-unsafe when an unsafe step is seen before the end).

Every window that has at least one known label is kept, so the moments right before a
failure are in every split.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from safepred.errors import DataError

LabelMode = Literal["at", "through"]
#: how an episode ended; only ``failure`` is absorbing, the others censor
ENDS = ("failure", "time_limit", "end_of_recording", "terminated")


@dataclass
class Windows:
    """Index of all windows: episode, last step, labels and which labels are known."""

    episode: np.ndarray  # (N,) int
    end: np.ndarray  # (N,) int, the step i the window ends at
    labels: np.ndarray  # (N, K) uint8, 0 where unknown
    window: int
    horizons: tuple[int, ...]
    label: LabelMode
    known: np.ndarray | None = None  # (N, K) bool; None: all known

    def __post_init__(self) -> None:
        if self.known is None:
            self.known = np.ones(self.labels.shape, bool)

    def __len__(self) -> int:
        return len(self.end)

    def subset(self, mask: np.ndarray) -> Windows:
        return Windows(self.episode[mask], self.end[mask], self.labels[mask], self.window,
                       self.horizons, self.label, self.known[mask])


def future_labels(safe: np.ndarray, horizons: list[int] | tuple[int, ...], label: LabelMode,
                  ends: np.ndarray, failure: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Labels and their known mask, each (len(ends), K), for windows ending at ``ends``.

    Args:
        safe: one episode's safety flags (T,).
        failure: the episode ended in a failure (absorbing); otherwise it was censored.
    """
    safe = np.asarray(safe, np.uint8)
    t, kmax = len(safe), max(horizons)
    ext = np.concatenate([safe, np.zeros(kmax + 1, np.uint8)])  # steps after the end
    labels, known = [], []
    if label == "at":
        for k in horizons:
            idx = ends + k
            labels.append(np.where(idx < t, ext[idx], 0))
            known.append((idx < t) | failure)
    elif label == "through":
        # prefix sums of unsafe steps: i..i+k is all safe iff no unsafe step inside
        unsafe = np.concatenate([[0], np.cumsum(1 - ext)])
        for k in horizons:
            stop = np.minimum(ends + k, t - 1)
            seen_unsafe = (unsafe[stop + 1] - unsafe[ends]) > 0
            labels.append((unsafe[ends + k + 1] - unsafe[ends]) == 0)
            known.append((ends + k < t) | failure | seen_unsafe)
    else:
        raise DataError(f"label must be 'at' or 'through', got {label!r}")
    labels_arr = np.stack(labels, 1).astype(np.uint8)
    known_arr = np.stack(known, 1)
    return np.where(known_arr, labels_arr, 0).astype(np.uint8), known_arr


def build_windows(safe_per_episode: list[np.ndarray], window: int, horizons: list[int],
                  label: LabelMode = "at", ends: list[str] | None = None) -> Windows:
    """All windows of ``window`` frames with labels (and known masks) at each horizon.

    Args:
        ends: how each episode ended (see ``ENDS``); ``None``: every episode censored.

    Raises:
        DataError: a bad window, horizon or end, or no episode holds a window.
    """
    if window < 1:
        raise DataError(f"window must be >= 1, got {window}")
    if not horizons or min(horizons) < 0:
        raise DataError(f"horizons must be a non-empty list of integers >= 1, got {horizons}")
    ends = list(ends) if ends is not None else ["end_of_recording"] * len(safe_per_episode)
    if len(ends) != len(safe_per_episode):
        raise DataError(f"{len(ends)} episode ends for {len(safe_per_episode)} episodes")
    bad = sorted({e for e in ends if e not in ENDS})
    if bad:
        raise DataError(f"unknown episode end(s) {bad}; use one of {list(ENDS)}")
    eps, last, labels, known = [], [], [], []
    for e, (safe, how) in enumerate(zip(safe_per_episode, ends, strict=True)):
        t = len(safe)
        if t < window:
            continue
        end = np.arange(window - 1, t)
        y, ok = future_labels(safe, horizons, label, end, failure=how == "failure")
        keep = ok.any(1)
        eps.append(np.full(int(keep.sum()), e))
        last.append(end[keep])
        labels.append(y[keep])
        known.append(ok[keep])
    if not eps or sum(len(x) for x in last) == 0:
        longest = max((len(s) for s in safe_per_episode), default=0)
        raise DataError(
            f"no samples: a window of {window} frames with a known label at horizon "
            f"{min(horizons)} needs an episode of at least {window + min(horizons)} steps "
            f"(or one that ends in a failure); the longest has {longest}; shorten the window "
            "or horizon, or collect longer episodes (collect.max_steps)"
        )
    return Windows(np.concatenate(eps), np.concatenate(last), np.concatenate(labels),
                   window, tuple(horizons), label, np.concatenate(known))
