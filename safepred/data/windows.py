"""Windows of m consecutive (image, action) pairs with safety labels at horizons k.

A window ending at step i of an episode covers steps i-m+1..i; its label at horizon k is
phi(x_{i+k}) (``label="at"``, the paper's problem) or "safe at every step i..i+k"
(``label="through"``, the conference code's variant). Windows never cross episodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from safepred.errors import DataError

LabelMode = Literal["at", "through"]


@dataclass
class Windows:
    """Index of all windows: which episode, the window's last step, labels per horizon."""

    episode: np.ndarray  # (N,) int
    end: np.ndarray  # (N,) int, the step i the window ends at
    labels: np.ndarray  # (N, K) uint8
    window: int
    horizons: tuple[int, ...]
    label: LabelMode

    def __len__(self) -> int:
        return len(self.end)

    def subset(self, mask: np.ndarray) -> Windows:
        return Windows(self.episode[mask], self.end[mask], self.labels[mask], self.window,
                       self.horizons, self.label)


def future_labels(safe: np.ndarray, horizons: list[int] | tuple[int, ...], label: LabelMode,
                  ends: np.ndarray) -> np.ndarray:
    """Labels (len(ends), K) for windows ending at ``ends`` of one episode's safety flags."""
    safe = np.asarray(safe, np.uint8)
    if label == "at":
        return np.stack([safe[ends + k] for k in horizons], 1)
    if label == "through":
        # prefix sums of unsafe steps: i..i+k is all safe iff no unsafe step inside
        unsafe = np.concatenate([[0], np.cumsum(1 - safe)])
        return np.stack([(unsafe[ends + k + 1] - unsafe[ends]) == 0 for k in horizons],
                        1).astype(np.uint8)
    raise DataError(f"label must be 'at' or 'through', got {label!r}")


def build_windows(safe_per_episode: list[np.ndarray], window: int, horizons: list[int],
                  label: LabelMode = "at") -> Windows:
    """All windows of ``window`` frames with labels at each of ``horizons``.

    Raises:
        DataError: a bad window or horizon, or no episode long enough for any window.
    """
    if window < 1:
        raise DataError(f"window must be >= 1, got {window}")
    if not horizons or min(horizons) < 0:
        raise DataError(f"horizons must be a non-empty list of integers >= 1, got {horizons}")
    kmax = max(horizons)
    eps, ends, labels = [], [], []
    for e, safe in enumerate(safe_per_episode):
        t = len(safe)
        if t < window + kmax:
            continue
        end = np.arange(window - 1, t - kmax)
        eps.append(np.full(len(end), e))
        ends.append(end)
        labels.append(future_labels(safe, horizons, label, end))
    if not ends:
        longest = max((len(s) for s in safe_per_episode), default=0)
        raise DataError(
            f"no samples: window {window} plus horizon {kmax} needs episodes of at least "
            f"{window + kmax} steps, the longest has {longest}; shorten the window or horizon, "
            "or collect longer episodes (collect.max_steps)"
        )
    return Windows(np.concatenate(eps), np.concatenate(ends), np.concatenate(labels),
                   window, tuple(horizons), label)
