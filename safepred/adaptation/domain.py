"""The valid input domain of a fitted model: what its training data looked like.

Per action dimension the range seen in training, widened by ``margin`` of its width; per
frame the range of mean pixel intensity seen in training, widened likewise but by at least
``INTENSITY_FLOOR`` (a simulator whose frames are nearly all background, like CartPole's,
sees a range of mean intensity 0.006 wide, and a camera noise that leaves the model as good
as on clean frames would fall outside a range widened by a share of that). A window
whose actions or frames fall outside is ``out_of_domain``: the monitor raises its alarm
for it (never a confident "safe") and says why, and its actions are clipped into the
domain before they reach the network (a finite action of 1e30 would overflow it).
"""

from __future__ import annotations

import numpy as np

#: the mean intensities a monitor that adapts its normalisation accepts: a frame darker
#: or brighter than this carries almost no contrast left to adapt to
ADAPTED_INTENSITY = (0.03, 0.97)
#: the least that the training frames' range of mean intensity is widened by, each side
#: (about 5 of 255 grey levels)
INTENSITY_FLOOR = 0.02


def _adapted(lo: float, hi: float) -> tuple[float, float]:
    """The intensity range a monitor that needs no exposure accepts: ``ADAPTED_INTENSITY``,
    never narrower than the training range ``lo``-``hi`` (CartPole's frames average 0.98)."""
    return min(lo, ADAPTED_INTENSITY[0]), max(hi, ADAPTED_INTENSITY[1])


class InputDomain:
    """Ranges of actions and of per-frame mean intensity (in [0, 1]) seen in training."""

    def __init__(self, margin: float = 0.1) -> None:
        self.margin = float(margin)
        self.action_low = np.zeros(0)
        self.action_high = np.zeros(0)
        self.intensity = np.array([0.0, 1.0])

    @property
    def fitted(self) -> bool:
        return self.action_low.size > 0

    def fit(self, actions: np.ndarray, intensities: np.ndarray,
            exposure_free: bool = False) -> InputDomain:
        """``actions`` (n, A) and per-frame mean intensities (n,) of the training frames.
        ``exposure_free``: the encoder reads no exposure (the frames' structures), so the
        intensity range is the one an adapting monitor accepts (``ADAPTED_INTENSITY``)."""
        a = np.asarray(actions, float)
        lo, hi = a.min(0), a.max(0)
        pad = self.margin * np.maximum(hi - lo, 1e-3)
        self.action_low, self.action_high = lo - pad, hi + pad
        m = np.asarray(intensities, float)
        pad = max(self.margin * float(m.max() - m.min()), INTENSITY_FLOOR)
        self.intensity = np.array([m.min() - pad, m.max() + pad])
        if exposure_free:
            self.intensity = np.array(_adapted(*self.intensity))
        return self

    def outside(self, intensities: np.ndarray, actions: np.ndarray,
                adapted: bool = False) -> np.ndarray:
        """Which steps (n,) have a frame (its mean intensity in [0, 1], ``intensities``
        (n,)) or an action (``actions`` (n, A)) outside the domain. ``adapted``: the
        monitor adapts its normalisation to the stream, which undoes a change of exposure
        or contrast, so only frames with almost no light or almost all of it
        (``ADAPTED_INTENSITY``, or beyond the training range where that reaches further)
        are outside for their intensity."""
        a = np.asarray(actions, float)
        if not self.fitted:
            return np.zeros(len(a), bool)
        bad_action = ((a < self.action_low) | (a > self.action_high)).any(1)
        m = np.asarray(intensities, float)
        lo, hi = _adapted(*self.intensity) if adapted else self.intensity
        return bad_action | (m < lo) | (m > hi)

    def clip(self, actions: np.ndarray) -> np.ndarray:
        """Actions clipped into the domain (what the network may safely see)."""
        if not self.fitted:
            return actions
        return np.clip(actions, self.action_low, self.action_high).astype(actions.dtype)

    def state(self) -> dict:
        return {"margin": self.margin, "action_low": self.action_low,
                "action_high": self.action_high, "intensity": self.intensity}

    @classmethod
    def from_state(cls, state: dict) -> InputDomain:
        out = cls(float(state["margin"]))
        out.action_low = np.asarray(state["action_low"], float)
        out.action_high = np.asarray(state["action_high"], float)
        out.intensity = np.asarray(state["intensity"], float)
        return out
