"""The valid input domain of a fitted model: what its training data looked like.

Per action dimension the range seen in training, widened by ``margin`` of its width; per
frame the range of mean pixel intensity seen in training, widened likewise but by at least
``INTENSITY_FLOOR`` (a simulator whose frames are nearly all background, like CartPole's,
sees a range of mean intensity 0.006 wide, and a camera noise that leaves the model as good
as on clean frames would fall outside a range widened by a share of that); and per frame
the least ``sharpness`` seen in training down the frame and across it, each lowered by
``margin`` of its training range but by at least ``SHARPNESS_FLOOR``: a frame blurrier,
in either direction, than any the model trained on is outside
(blur moves neither the mean intensity nor, enough to notice, the latent shift score),
unless the fitted model was found to read such blur as well as sharp frames on cal
(``tolerates``: ``admit_blur`` then lowers the bound to the blurred cal frames'). A
window whose actions or frames fall outside is ``out_of_domain``: the monitor raises its
alarm for it (never a confident "safe") and says why, and its actions are clipped into the
domain before they reach the network (a finite action of 1e30 would overflow it).

A frame the model cannot judge is outside too (``featureless``): one with almost no
contrast (a grey std under ``CONTRAST_SHARE`` of what all but ``RARE`` of the training
frames had, and never less than ``CONTRAST_FLOOR``: a covered or failed camera, a
uniform colour), one without any gradient along a direction in which all but ``RARE`` of
the training frames had edges, and one without structure (``spread``: less than
``STRUCTURE_SHARE`` of the share of its contrast that all but ``RARE`` of the training
frames held at the scale of an eighth of the frame: pixel noise, a torn readout). In the
loop a camera that sends the same frame over and over (``frozen``: more identical frames
in a row than the training episodes held, between ``STILL_FLOOR`` and ``STILL_CAP``) is
outside as well. The training frames' rare quantiles, not their extremes, set the rules,
so a few blank frames at the start of a recording cannot switch them off. Each rule says
why (``reasons``). A uniform frame (``CONTRAST_FLOOR``) and a camera frozen for
``STILL_CAP`` frames are outside for every model, whatever it was fitted with.
"""

from __future__ import annotations

import numpy as np

from safepred.adaptation.corruptions import box_mean

#: the mean intensities a monitor that adapts its normalisation accepts: a frame darker
#: or brighter than this carries almost no contrast left to adapt to
ADAPTED_INTENSITY = (0.03, 0.97)
#: the least that the training frames' range of mean intensity is widened by, each side
#: (about 5 of 255 grey levels)
INTENSITY_FLOOR = 0.02
#: the width of the box that ``sharpness`` blurs a frame with again (pixels)
REBLUR = 9
#: the least that the training frames' lowest sharpness is lowered by: a quarter of what
#: the narrowest blur (a 3-pixel box, about 2/9) takes from a sharp edge. CartPole's
#: frames span a sharpness range 0.01 wide; a colour cast, which re-weighs the channels
#: in the grey frame, moves it by about that much.
SHARPNESS_FLOOR = 0.05
#: what a blur must leave of the fitted model on cal, at every horizon, for the domain to
#: admit it: AUROC within 0.03 of the sharp frames', calibrated ECE at most 0.05 and the
#: alarm's FPR at most 0.05 above the sharp frames' (the targets a mild camera
#: degradation is held to)
BLUR_TOLERANCE = {"auroc": 0.03, "ece": 0.05, "fpr": 0.05}
#: the least grey std (contrast) a frame may have, as a share of the least a training
#: frame had: the strongest contrast loss the monitor adapts to (``contrast`` severity 3)
#: leaves 0.2 of it, a frame under a tenth has nothing left to read
CONTRAST_SHARE = 0.1
#: a grey std below half a grey level is a uniform frame: outside for every model
CONTRAST_FLOOR = 0.5 / 255
#: the share of training frames allowed below a rule's quantile (blank warm-up frames,
#: a dropped frame): the rules start from the training frames' 0.1 % quantiles
RARE = 0.001
#: the least share of a frame's contrast left at a coarse scale (8 x 8 blocks), as a
#: share of the least a training frame had. Frames of pure pixel noise keep 0.13; the
#: least a clean frame kept is 0.47 (CartPole) to 0.84 (Donkey), and no camera
#: degradation (severity 3 noise included) takes it lower than 0.43 (CartPole)
STRUCTURE_SHARE = 0.5
#: the fewest identical frames in a row that make a camera ``frozen`` (a camera slower
#: than the loop repeats its last frame a few times; half a second at 20 Hz does not)
STILL_FLOOR = 10
#: the most identical frames in a row any model admits (5 s at 20 Hz)
STILL_CAP = 100
#: each rule of the domain (``InputDomain.breaks``) and the reason an answer gives for it
REASONS = {"action": "an action outside the range trained on",
           "dark": "frame too dark", "bright": "frame too bright",
           "blur": "frame blurrier than any trained on",
           "featureless": "featureless frame (almost no contrast or no edges)",
           "structure": "frame without structure (noise)"}


def tolerates(sharp: list[dict[str, float]], blurred: list[dict[str, float]]) -> bool:
    """Whether the model reads blurred frames as well as sharp ones: per horizon, the
    ``auroc``, ``ece`` and alarm ``fpr`` of both (lists of dicts, one per horizon) within
    ``BLUR_TOLERANCE``. A horizon whose AUROC is undefined (one class) decides nothing."""
    t = BLUR_TOLERANCE
    for a, b in zip(sharp, blurred, strict=True):
        if np.isfinite(a["auroc"]) and np.isfinite(b["auroc"]) and \
                b["auroc"] < a["auroc"] - t["auroc"]:
            return False
        if b["ece"] > t["ece"] or b["fpr"] > a["fpr"] + t["fpr"]:
            return False
    return True


def sharpness(gray: np.ndarray, per_direction: bool = True) -> np.ndarray:
    """How sharp each frame's edges are, in [0, 1], from grey frames (n, H, W) of any
    scale: the share of the energy of the frame's gradient (differences of neighbouring
    pixels) that a further box blur of width ``REBLUR`` along the same direction takes
    away, down the frame and across it (n, 2): a blur along one direction only (a camera
    moving sideways) lowers that direction's. A sharp step keeps 1/9 of it, a step
    already spread over w pixels about w/9. It is a ratio, so a change of exposure or
    contrast leaves it as it was; sensor noise, which is sharp, raises it. A direction
    without any gradient is nan (it has no edge to judge). ``per_direction`` False pools
    both directions' energy (n, 1): the measure of models saved before the directions
    were judged apart, which a sideways blur hardly moves."""
    g = np.asarray(gray, np.float64)
    if g.ndim != 3:
        raise ValueError(f"grey frames must be (n, H, W), got {g.shape}")
    kept = np.zeros((len(g), 2))
    total = np.zeros((len(g), 2))
    for i, axis in enumerate((1, 2)):
        kept[:, i] = (np.diff(box_mean(g, REBLUR // 2, axis), axis=axis) ** 2).sum((1, 2))
        total[:, i] = (np.diff(g, axis=axis) ** 2).sum((1, 2))
    if not per_direction:
        kept, total = kept.sum(1, keepdims=True), total.sum(1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, 1.0 - kept / np.where(total > 0, total, 1.0), np.nan)


def _adapted(lo: float, hi: float) -> tuple[float, float]:
    """The intensity range a monitor that needs no exposure accepts: ``ADAPTED_INTENSITY``,
    never narrower than the training range ``lo``-``hi`` (CartPole's frames average 0.98)."""
    return min(lo, ADAPTED_INTENSITY[0]), max(hi, ADAPTED_INTENSITY[1])


class InputDomain:
    """Ranges of actions and of per-frame mean intensity (in [0, 1]) seen in training, and
    the least per-frame ``sharpness`` per direction (none: not fitted, as in models saved
    before it; one, both directions pooled, in models saved before the directions were
    judged apart)."""

    def __init__(self, margin: float = 0.1) -> None:
        self.margin = float(margin)
        self.action_low = np.zeros(0)
        self.action_high = np.zeros(0)
        self.intensity = np.array([0.0, 1.0])
        #: the least sharpness down and across the frame (2,), both pooled (1,) or none (0,)
        self.sharpness_low = np.zeros(0)
        #: the strongest blur severity (``corruptions.SEVERITIES``) admitted (0: none)
        self.blur_admitted = 0
        #: the same for a monitor that adapts its normalisation to the stream, which can
        #: read blur that the fitted statistics cannot
        self.sharpness_low_adapted = np.zeros(0)
        self.blur_admitted_adapted = 0
        #: per direction, whether every training frame had a gradient along it
        self.edges_always = np.zeros(0, bool)
        #: the least grey std a frame may have, and the least share of it at a coarse
        #: scale (``spread``; nan: not judged)
        self.contrast_low = float("nan")
        self.structure_low = float("nan")
        #: the most identical frames in a row a stream may send (0: not judged)
        self.still_max = 0

    @property
    def fitted(self) -> bool:
        return self.action_low.size > 0

    @property
    def judges_blur(self) -> bool:
        """Whether frames are judged by their sharpness at all."""
        return self.sharpness_low.size > 0

    @property
    def judges_features(self) -> bool:
        """Whether featureless frames (``contrast_low``, edges, structure) are judged."""
        return bool(np.isfinite(self.contrast_low))

    @property
    def frozen_after(self) -> int:
        """How many identical frames in a row it admits: the fitted ``still_max``, or
        ``STILL_CAP`` for a domain fitted without it."""
        return self.still_max if self.still_max > 0 else STILL_CAP

    @property
    def per_direction(self) -> bool:
        """Whether each direction's sharpness has its own bound (False: pooled, or none)."""
        return self.sharpness_low.size == 2

    def fit(self, actions: np.ndarray, intensities: np.ndarray,
            exposure_free: bool = False, sharpnesses: np.ndarray | None = None,
            spreads: np.ndarray | None = None, still: int | None = None
            ) -> InputDomain:
        """``actions`` (n, A) and per-frame mean intensities (n,) of the training frames.
        ``exposure_free``: the encoder reads no exposure (the frames' structures), so the
        intensity range is the one an adapting monitor accepts (``ADAPTED_INTENSITY``).
        ``sharpnesses``: the training frames' ``sharpness`` (n, 2) (nan for a direction
        without edges); without it no frame is outside for its blur. ``spreads``: their
        ``spread`` (n, 2) on the [0, 1] scale, and ``still``: the longest run of
        identical frames in a training episode (``still_runs``); without them no frame is
        judged featureless or frozen."""
        a = np.asarray(actions, float)
        lo, hi = a.min(0), a.max(0)
        pad = self.margin * np.maximum(hi - lo, 1e-3)
        self.action_low, self.action_high = lo - pad, hi + pad
        m = np.asarray(intensities, float)
        pad = max(self.margin * float(m.max() - m.min()), INTENSITY_FLOOR)
        self.intensity = np.array([m.min() - pad, m.max() + pad])
        if exposure_free:
            self.intensity = np.array(_adapted(*self.intensity))
        self.sharpness_low = self._below(sharpnesses)
        self.sharpness_low_adapted = self.sharpness_low.copy()
        self.blur_admitted = self.blur_admitted_adapted = 0
        self.edges_always = np.zeros(0, bool)
        self.contrast_low = self.structure_low = float("nan")
        self.still_max = 0
        if spreads is not None and sharpnesses is not None:
            c = np.asarray(spreads, float).reshape(-1, 2)
            self.contrast_low = max(CONTRAST_SHARE * float(np.quantile(c[:, 0], RARE)),
                                    CONTRAST_FLOOR)
            lit = c[c[:, 0] > CONTRAST_FLOOR]  # a blank frame has no structure to count
            coarse = lit[np.isfinite(lit[:, 1]), 1]
            self.structure_low = STRUCTURE_SHARE * float(np.quantile(coarse, RARE)) \
                if coarse.size else 0.0
            s = np.asarray(sharpnesses, float)
            s = s.reshape(len(s), -1)[c[:, 0] > CONTRAST_FLOOR]
            self.edges_always = np.isfinite(s).mean(0) >= 1 - RARE if len(s) else \
                np.zeros(s.shape[1], bool)
        if still is not None:
            self.still_max = int(np.clip(still, STILL_FLOOR, STILL_CAP))
        return self

    def _below(self, sharpnesses: np.ndarray | None) -> np.ndarray:
        """Per direction, the least of ``sharpnesses`` (n, d) less the margin (none for
        no sharpness; a direction without any edge in any frame is never judged)."""
        if sharpnesses is None:
            return np.zeros(0)
        s = np.asarray(sharpnesses, float)
        s = s.reshape(len(s), -1)
        out = np.full(s.shape[1], -np.inf)
        for j in range(s.shape[1]):
            v = s[np.isfinite(s[:, j]), j]
            if v.size:
                out[j] = v.min() - max(self.margin * (v.max() - v.min()), SHARPNESS_FLOOR)
        return out if np.isfinite(out).any() else np.zeros(0)

    def admit_blur(self, severity: int, sharpnesses: np.ndarray, adapted: bool = False
                   ) -> InputDomain:
        """Admit frames as blurred as cal frames at blur ``severity`` (their
        ``sharpness``, ``sharpnesses`` (n, d)), which the model was found to read as well
        as sharp ones (``tolerates``): each direction's bound falls to their least, less
        the margin. ``adapted``: the bound of a monitor that adapts its normalisation,
        found to read them with statistics adapted to the blurred frames."""
        low = self._below(sharpnesses)
        if not self.judges_blur or low.shape != self.sharpness_low.shape:
            return self
        if adapted:
            self.sharpness_low_adapted = np.minimum(self.sharpness_low_adapted, low)
            self.blur_admitted_adapted = int(severity)
        else:
            self.sharpness_low = np.minimum(self.sharpness_low, low)
            self.blur_admitted = int(severity)
        return self

    def frame_sharpness(self, gray: np.ndarray) -> np.ndarray:
        """``sharpness`` of grey frames (n, H, W) as this domain's bound measures it
        (per direction, or pooled; only read where it ``judges_blur``)."""
        return sharpness(gray, self.per_direction)

    def outside(self, intensities: np.ndarray, actions: np.ndarray,
                adapted: bool = False, sharpnesses: np.ndarray | None = None,
                spreads: np.ndarray | None = None) -> np.ndarray:
        """Which steps (n,) are outside the domain (``reasons`` says why)."""
        return self.reasons(intensities, actions, adapted, sharpnesses, spreads) != ""

    def reasons(self, intensities: np.ndarray, actions: np.ndarray,
                adapted: bool = False, sharpnesses: np.ndarray | None = None,
                spreads: np.ndarray | None = None) -> np.ndarray:
        """Per step (n,), why it is outside the domain (the first rule of ``breaks`` that
        it breaks, in ``REASONS``' words), or "" inside it."""
        why = np.full(len(np.asarray(actions)), "", dtype=object)
        rules = self.breaks(intensities, actions, adapted, sharpnesses, spreads)
        for rule, broken in reversed(rules.items()):  # the first rule says
            why[broken] = REASONS[rule]
        return why

    def breaks(self, intensities: np.ndarray, actions: np.ndarray,
               adapted: bool = False, sharpnesses: np.ndarray | None = None,
               spreads: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Per rule (``REASONS``' keys, in order), which steps (n,) break it: their frame
        (its mean intensity in [0, 1], ``intensities`` (n,), its ``frame_sharpness``,
        ``sharpnesses`` (n, d), its ``spread``, ``spreads`` (n, 2)) or their action
        (``actions`` (n, A)). ``adapted``: the monitor adapts its normalisation to the
        stream, which undoes a change of exposure or contrast, so only frames with almost
        no light or almost all of it (``ADAPTED_INTENSITY``, or beyond the training range
        where that reaches further) are outside for their intensity; it judges blur by
        the bound fitted with adapted statistics (``admit_blur``). A domain not fitted
        judges only uniform frames (``CONTRAST_FLOOR``)."""
        a = np.asarray(actions, float)
        rules: dict[str, np.ndarray] = {}
        if self.fitted:
            m = np.asarray(intensities, float)
            lo, hi = _adapted(*self.intensity) if adapted else self.intensity
            rules["action"] = ((a < self.action_low) | (a > self.action_high)).any(1)
            rules["dark"], rules["bright"] = m < lo, m > hi
            if sharpnesses is not None and self.judges_blur:
                low = self.sharpness_low_adapted if adapted else self.sharpness_low
                s = np.asarray(sharpnesses, float).reshape(len(a), -1)
                rules["blur"] = (s < low).any(1)  # nan (no edges) is the featureless rule's
        if spreads is not None:
            c = np.asarray(spreads, float).reshape(len(a), 2)
            judged = self.fitted and self.judges_features
            flat = ~(c[:, 0] >= (self.contrast_low if judged else CONTRAST_FLOOR))  # nan too
            if judged and sharpnesses is not None:
                s = np.asarray(sharpnesses, float).reshape(len(a), -1)
                if s.shape[1] == self.edges_always.size:
                    flat |= (np.isnan(s) & self.edges_always).any(1)
            rules["featureless"] = flat
            if judged:
                rules["structure"] = ~flat & (c[:, 1] < self.structure_low)
        return rules

    def clip(self, actions: np.ndarray) -> np.ndarray:
        """Actions clipped into the domain (what the network may safely see)."""
        if not self.fitted:
            return actions
        return np.clip(actions, self.action_low, self.action_high).astype(actions.dtype)

    def state(self) -> dict:
        def bound(low: np.ndarray) -> float | list[float] | None:
            # None (not -inf) keeps an exported monitor.json plain JSON; one pooled bound
            # is a number, as models saved before the directions were judged apart hold
            if not low.size:
                return None
            values = [float(v) if np.isfinite(v) else None for v in low]
            return values[0] if len(values) == 1 else values

        return {"margin": self.margin, "action_low": self.action_low,
                "action_high": self.action_high, "intensity": self.intensity,
                "sharpness_low": bound(self.sharpness_low),
                "blur_admitted": int(self.blur_admitted),
                "sharpness_low_adapted": bound(self.sharpness_low_adapted),
                "blur_admitted_adapted": int(self.blur_admitted_adapted),
                "edges_always": [bool(v) for v in self.edges_always],
                "contrast_low": float(self.contrast_low)
                if np.isfinite(self.contrast_low) else None,
                "structure_low": float(self.structure_low)
                if np.isfinite(self.structure_low) else None,
                "still_max": int(self.still_max)}

    @classmethod
    def from_state(cls, state: dict) -> InputDomain:
        def bound(low) -> np.ndarray:
            if low is None:
                return np.zeros(0)
            return np.array([-np.inf if v is None else float(v) for v in np.ravel([low])])

        out = cls(float(state["margin"]))
        out.action_low = np.asarray(state["action_low"], float)
        out.action_high = np.asarray(state["action_high"], float)
        out.intensity = np.asarray(state["intensity"], float)
        out.sharpness_low = bound(state.get("sharpness_low"))
        out.blur_admitted = int(state.get("blur_admitted", 0))
        out.sharpness_low_adapted = bound(state.get("sharpness_low_adapted",
                                                    state.get("sharpness_low")))
        out.blur_admitted_adapted = int(state.get("blur_admitted_adapted", 0))
        out.edges_always = np.array(state.get("edges_always") or [], bool)
        for name in ("contrast_low", "structure_low"):
            low = state.get(name)
            setattr(out, name, float("nan") if low is None else float(low))
        out.still_max = int(state.get("still_max", 0))
        return out


def spread(gray: np.ndarray) -> np.ndarray:
    """Per grey frame (n, H, W), what there is to read (n, 2): its std (contrast, on the
    frames' own scale) and the share of that std left at a coarse scale, the std of its
    means over blocks an eighth of the frame wide (nan without contrast). A scene keeps
    most of its contrast at that scale; pixel noise keeps about 1/8 of it."""
    g = np.asarray(gray, np.float64)
    n, h, w = g.shape
    b = max(2, min(h, w) // 8)
    hb, wb = max(h // b, 1), max(w // b, 1)
    blocks = g[:, :hb * b, :wb * b].reshape(n, hb, min(b, h), wb, min(b, w)).mean((2, 4))
    std = g.reshape(n, -1).std(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        coarse = np.where(std > 0, blocks.reshape(n, -1).std(1) / np.where(std > 0, std, 1),
                          np.nan)
    return np.stack([std, coarse], 1)


def still_runs(frames: np.ndarray, run: int = 0, previous: np.ndarray | None = None
               ) -> np.ndarray:
    """For each of ``frames`` (n, ...) in order, how many identical frames in a row
    end at it (1: it differs from the one before); ``previous`` and ``run``: the
    frame before them and its run, for a stream."""
    x = np.asarray(frames)
    out = np.zeros(len(x), np.int64)
    for i in range(len(x)):
        before = x[i - 1] if i else previous
        same = before is not None and np.array_equal(x[i], before)
        run = run + 1 if same else 1
        out[i] = run
    return out
