"""Where the camera points: a mount that moved since training, noticed and undone from the
deployment's own unlabelled frames.

One frame cannot tell a moved camera from a moved car, but a deployment can: averaged over
many frames, a lane-keeping car's view is steady, and a camera that was knocked sideways,
rolled or re-mounted shows that average displaced against the training frames' average.
``align`` finds the rotation and translation that best map the training mean frame onto a
deployment's (phase correlation over a grid of roll angles, refined); ``Mount`` holds the
training mean and the estimates' spread on clean cal drives (what "moved" means);
``MountTracker`` follows a deployment's running mean frame, re-estimates every few frames
and gives the correction that ``warp`` applies to each frame before the encoder.

A car leaving its lane also looks like a camera turned sideways: its road slides and turns
in the frame. With a ``lag`` (the model's longest horizon), a frame joins the running
mean only once its drive has gone on for ``lag`` more frames, so the last frames before a
drive's end (a departure, when the end is a failure) never do; the training mean and the
clean thresholds are taken the same way. It needs no label: only that the drive went on.

A move is ``(dx, dy, angle)``: a scene point seen at pixel p in training is seen at
``R(angle) (p - c) + c + (dx, dy)`` (c the frame's centre; x to the right, y down, the
angle in degrees, positive clockwise on screen). A camera whose picture was squeezed into
the frame (a 4:3 camera read as a square frame: ``aspect`` 4/3, the frame's vertical
scale over its horizontal one against the camera's) rolls in its own pixels, so R is the
camera's rotation seen through the squeeze, D R D^-1 with D = diag(1, aspect); dx, dy are
the frame's pixels. numpy only (it runs on the car).
"""

from __future__ import annotations

from collections import deque

import numpy as np


def affine(dx: float = 0.0, dy: float = 0.0, angle: float = 0.0, scale: float = 1.0,
           size: tuple[int, int] = (64, 64), aspect: float = 1.0) -> np.ndarray:
    """The 2 x 3 matrix of the move (module doc; ``scale`` > 1 magnifies about the centre;
    ``aspect``: the camera's squeeze into the frame) on a frame of ``size`` (H, W), in
    (x, y) pixel coordinates."""
    h, w = size
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    t = np.radians(angle)
    r = scale * np.array([[np.cos(t), -np.sin(t) / aspect], [aspect * np.sin(t), np.cos(t)]])
    return np.hstack([r, (c - r @ c + np.array([dx, dy]))[:, None]])


def warp(images: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """``images`` (..., H, W) as a camera moved by ``matrix`` (``affine``) sees them:
    out(p') = in(M^-1 p'), bilinear, the border repeated where the view has no pixel.
    Float in, float out; the last two axes are the frame's."""
    x = np.asarray(images, np.float64)
    return sample(x, sampler(matrix, x.shape[-2:]))


def sampler(matrix: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, ...]:
    """What ``sample`` needs to apply ``matrix`` to frames of ``size`` (H, W): each output
    pixel's four source pixels (flat indices) and their bilinear weights, computed once
    for a move that many frames share."""
    h, w = int(size[0]), int(size[1])
    inv = np.linalg.inv(np.vstack([matrix, [0.0, 0.0, 1.0]]))[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    sx = np.clip(inv[0, 0] * xx + inv[0, 1] * yy + inv[0, 2], 0, w - 1)
    sy = np.clip(inv[1, 0] * xx + inv[1, 1] * yy + inv[1, 2], 0, h - 1)
    x0, y0 = np.minimum(sx.astype(np.int64), w - 2), np.minimum(sy.astype(np.int64), h - 2)
    fx, fy = (sx - x0).ravel(), (sy - y0).ravel()
    i = (y0 * w + x0).ravel()
    index = np.stack([i, i + 1, i + w, i + w + 1])
    weight = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy])
    return index, weight, (h, w)


def sample(images: np.ndarray, how: tuple[np.ndarray, ...]) -> np.ndarray:
    """``images`` (..., H, W) resampled as ``sampler`` says (the dtype of the input,
    floating)."""
    index, weight, (h, w) = how
    flat = images.reshape(-1, h * w)
    out = np.einsum("cki,ki->ci", np.take(flat, index, axis=1), weight.astype(flat.dtype))
    return out.reshape(images.shape)


def undo(move: np.ndarray, size: tuple[int, int], aspect: float = 1.0) -> np.ndarray:
    """The matrix that maps a view moved by ``move`` (dx, dy, angle) back to training's."""
    m = np.vstack([affine(*move, size=size, aspect=aspect), [0.0, 0.0, 1.0]])
    return np.linalg.inv(m)[:2]


def joined(drives, lag: int) -> np.ndarray:
    """The mean grey frame (H, W) of the frames of ``drives`` (each (T, H, W)) that ``lag``
    more frames of their drive follow: the frames a tracker with that lag joins."""
    total, count = None, 0
    for g in drives:
        kept = np.asarray(g, np.float64)[:max(len(g) - lag, 0)]
        if len(kept):
            total = kept.sum(0) if total is None else total + kept.sum(0)
            count += len(kept)
    if total is None:
        raise ValueError(f"no drive is longer than the mount's lag of {lag} frames")
    return total / count


def _features(frame: np.ndarray) -> np.ndarray:
    """A mean frame as its edges (a gradient magnitude, slightly smoothed: the road's
    lines and the horizon, not the shading or the light's level), standardised."""
    g = np.asarray(frame, np.float64)
    g = _smooth(g, 1)
    gy, gx = np.gradient(g)
    e = np.hypot(gx, gy)
    return (e - e.mean()) / (e.std() + 1e-12)


def _smooth(x: np.ndarray, r: int) -> np.ndarray:
    """A separable 1-2-1 smoothing applied ``r`` times (edges repeated)."""
    for _ in range(r):
        p = np.pad(x, 1, mode="edge")
        x = (p[:-2] + 2 * p[1:-1] + p[2:]) / 4
        x = (x[:, :-2] + 2 * x[:, 1:-1] + x[:, 2:]) / 4
    return x


def shear(slide: float, pivot: float) -> np.ndarray:
    """The 3 x 3 matrix of the ground's sideways slide under a car off its line: a point
    on row y moves by ``slide * (y - pivot)`` pixels to the right (nothing on the horizon
    row ``pivot``, most near the car). A lateral offset d of a camera at height H over a
    ground plane is exactly this, with slide = -d / H: the car's own move, not the mount's."""
    return np.array([[1.0, slide, -slide * pivot], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def _moved(move: np.ndarray, slide: float, pivot: float | None, size,
           aspect: float = 1.0) -> np.ndarray:
    """The 2 x 3 matrix of a mount's ``move`` seen from a car whose ground slid by
    ``slide`` about row ``pivot`` (``shear``; none without a pivot)."""
    a = np.vstack([affine(*move, size=size, aspect=aspect), [0.0, 0.0, 1.0]])
    return (a if pivot is None else a @ shear(slide, pivot))[:2]


def horizon(reference: np.ndarray) -> float:
    """The row of a mean frame whose horizontal edges are strongest (the horizon, where
    the ground meets the sky): where ``shear`` pivots."""
    gy = np.gradient(_smooth(np.asarray(reference, np.float64), 1), axis=0)
    return float(np.argmax(np.abs(gy).mean(1)))


def align(reference: np.ndarray, current: np.ndarray, max_angle: float = 15.0,
          max_shift: float = 0.2, iterations: int = 12, cache: dict | None = None,
          pivot: float | None = None, aspect: float = 1.0) -> tuple[np.ndarray, float]:
    """The move (dx, dy, angle) that best maps mean frame ``reference`` (H, W) onto
    ``current``, and how well the moved reference then matches (the correlation of
    their edge images, 1 a perfect match). Gauss-Newton on the edge images' squared
    difference, started from the best of a grid of rolls within ``max_angle`` degrees,
    each with its translation by cross-correlation within ``max_shift`` of the frame's
    size; the move found stays within those limits. ``cache``: a dict that keeps what
    depends on the reference alone (its edges, its rolled spectra) between calls.
    ``pivot``: the horizon row; the fit then also lets the ground slide about it
    (``shear``: a car that keeps off its lane's centre), which is not part of the move.
    ``aspect``: the camera's squeeze into the frame (module doc); the roll is the
    camera's."""
    cache = {} if cache is None else cache
    if "ref" not in cache:
        ref = _features(reference)
        angles = np.arange(-max_angle, max_angle + 1e-9, 3.0)
        cache.update(ref=ref, angles=angles, spectra=[
            np.conj(np.fft.fft2(warp(ref, affine(angle=a, size=ref.shape, aspect=aspect))))
            for a in angles])
    ref, cur = cache["ref"], _features(current)
    h, w = ref.shape
    b = max(2, h // 10)
    inner = np.zeros((h, w), bool)
    inner[b:h - b, b:w - b] = True
    limit = np.array([max_shift * w, max_shift * h, max_angle])
    lags = np.abs((np.arange(h) + h // 2) % h - h // 2)[:, None] <= limit[1]
    lags = lags & (np.abs((np.arange(w) + w // 2) % w - w // 2)[None] <= limit[0])
    fc = np.fft.fft2(cur)
    best, move = -np.inf, np.zeros(3)
    for angle, spectrum in zip(cache["angles"], cache["spectra"], strict=True):
        c = np.where(lags, np.real(np.fft.ifft2(fc * spectrum)), -np.inf)
        iy, ix = np.unravel_index(int(np.argmax(c)), c.shape)
        if c[iy, ix] > best:
            best = c[iy, ix]
            move = np.array([(ix + w // 2) % w - w // 2, (iy + h // 2) % h - h // 2, angle],
                            np.float64)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    slide = 0.0
    for _ in range(iterations):
        moved = warp(ref, _moved(move, slide, pivot, (h, w), aspect))
        gy, gx = np.gradient(moved)
        # how the moved reference changes with each part: content that moves by v
        # changes the image by -grad . v (a roll moves it about the centre, per degree,
        # through the squeeze; the ground's slide moves each row by its distance below
        # the horizon)
        vx, vy = -(yy - cy - move[1]) / aspect, aspect * (xx - cx - move[0])
        parts = [gx[inner], gy[inner], (gx * vx + gy * vy)[inner] * np.pi / 180.0]
        if pivot is not None:
            parts.append((gx * (yy - move[1] - pivot))[inner])
        jac = -np.stack(parts, 1)
        delta = np.linalg.lstsq(jac, cur[inner] - moved[inner], rcond=None)[0]
        delta = np.clip(delta, -2.0, 2.0)
        move = np.clip(move + delta[:3], -limit, limit)
        if pivot is not None:
            slide = float(np.clip(slide + np.clip(delta[3], -0.05, 0.05), -0.5, 0.5))
        if np.abs(delta[:3]).max() < 0.02 and (pivot is None or abs(delta[3]) < 1e-3):
            break
    moved = warp(ref, _moved(move, slide, pivot, (h, w), aspect))[inner]
    match = float(np.corrcoef(moved, cur[inner])[0, 1])
    return move, match


class Mount:
    """The training view, and how far a clean deployment's estimate strays from it.

    A deployment's estimate settles as its mean frame gathers drives: a few hundred
    frames pin the roll and the pitch (the horizon), the sideways offset needs more (a
    curve shifts a drive's road). So the thresholds are per ``stage``: frames seen, in
    doublings from ``min_frames``; each is the ``quantile`` of the largest estimate per
    part that clean cal deployments (cal drives in random order, one after another) show
    at that stage, widened by ``margin`` (cal's deployments share drives, so their
    quantile is an estimate, not a bound) and never below ``floor`` (a pixel's half, half a
    degree: a smaller move costs the encoder nothing). A part whose threshold at a stage
    exceeds an eighth of the search or twice the floor, whichever is larger (sideways,
    before the drives settle it), is not judged there: the monitor cannot yet tell.

    Args:
        min_frames: frames a deployment averages before its first estimate.
        every: frames between estimates.
        memory: the running mean's reach in frames (a cumulative mean up to it, then an
            exponential one of that length), so that a camera knocked mid-deployment is
            found again.
        quantile: the share of clean cal deployments whose every estimate at a stage
            stays within its thresholds.
        max_angle, max_shift: the widest roll searched (degrees) and the widest offset
            (a share of the frame's size); a move at either edge is beyond correcting.
        ground: the camera looks ahead over the ground (``System.ground_camera``): the
            alignment lets the ground slide about the reference's horizon row
            (``shear``), so a car that keeps off its lane's centre, or drives elsewhere
            under a new palette, is not read as a camera moved sideways.
        aspect: the camera's squeeze into the frame (``System.camera_aspect``; module
            doc), so that a roll is the camera's.
        lag: frames a frame waits, within its drive, before it joins the running mean
            (module doc; 0: at once, as a model saved before it).
    """

    #: the smallest threshold per part (px, px, degrees), and the widening of cal's
    floor = np.array([0.5, 0.5, 0.5])
    margin = 1.5

    def __init__(self, min_frames: int = 100, every: int = 25, memory: int = 1600,
                 quantile: float = 0.99, max_angle: float = 15.0, max_shift: float = 0.2,
                 ground: bool = False, aspect: float = 1.0, lag: int = 0) -> None:
        if not aspect > 0:
            raise ValueError(f"the camera's aspect must be > 0, got {aspect}")
        if int(lag) < 0:
            raise ValueError(f"the mount's lag must be >= 0 frames, got {lag}")
        self.lag = int(lag)
        self.aspect = float(aspect)
        self.min_frames, self.every, self.memory = int(min_frames), int(every), int(memory)
        self.quantile, self.max_angle = float(quantile), float(max_angle)
        self.max_shift, self.ground = float(max_shift), bool(ground)
        #: the row the ground slides about (``horizon`` of the reference; None: no slide)
        self.pivot: float | None = None
        self.reference = np.zeros((0, 0))
        #: per stage (rows) and part of a move (dx, dy, angle): the largest clean estimate
        self.thresholds = np.full((self.stages, 3), np.inf)
        self.cache: dict = {}  # what ``align`` keeps of the reference (not saved)

    @property
    def stages(self) -> int:
        """Doublings of ``min_frames`` up to ``memory`` (the last stage holds beyond)."""
        return max(1, int(np.ceil(np.log2(max(self.memory / self.min_frames, 1.0)))) + 1)

    def stage(self, frames: int) -> int:
        """The stage of a deployment that has seen ``frames`` frames."""
        return int(min(self.stages - 1, np.floor(np.log2(max(frames / self.min_frames, 1.0)))))

    @property
    def fitted(self) -> bool:
        return self.reference.size > 0

    def fit(self, reference: np.ndarray, clean: list[np.ndarray], deployments: int = 40,
            seed: int = 0) -> Mount:
        """``reference``: the training frames' mean grey frame (H, W) in [0, 1];
        ``clean``: the grey frames (T, H, W) of held-out clean drives (cal), strung in
        random order into ``deployments`` streams of ``memory`` frames or more, each
        tracked as one deployment (the streams share drives: the thresholds are an
        estimate of the quantile, not a bound). With a ``lag`` the reference should be
        the mean of the training frames that ``lag`` more frames of their drive follow
        (``joined``), and each drive's last ``lag`` frames here never join."""
        self.reference = np.asarray(reference, np.float64)
        self.pivot = horizon(self.reference) if self.ground else None
        self.cache = {}
        total = sum(max(len(g) - self.lag, 0) for g in clean)
        if len(clean) < 10 or total < self.min_frames * 4:
            raise ValueError(f"need at least 10 clean drives and {self.min_frames * 4} "
                             f"frames to fit the mount's thresholds, got {len(clean)} drives "
                             f"of {total} frames")
        rng = np.random.default_rng(seed)
        worst = np.zeros((deployments, self.stages, 3))
        for d in range(deployments):
            tracker = MountTracker(self, judge=False)
            while tracker.frames < self.memory * 2:
                for g in clean[int(rng.integers(len(clean)))]:
                    if tracker.update(g):
                        st = self.stage(tracker.frames)
                        worst[d, st] = np.maximum(worst[d, st], np.abs(tracker.move))
                tracker.end_drive()
        rank = min(deployments, int(np.ceil(self.quantile * (deployments + 1))))
        self.thresholds = np.maximum(np.sort(worst, 0)[rank - 1] * self.margin, self.floor)
        return self

    @property
    def edge(self) -> np.ndarray:
        """The search's limits per part (px, px, degrees)."""
        h, w = self.reference.shape
        return np.array([self.max_shift * w, self.max_shift * h, self.max_angle])

    def judged(self, stage: int) -> np.ndarray:
        """Which parts (3,) a deployment at ``stage`` is judged on."""
        return self.thresholds[stage] <= np.maximum(self.edge / 8, 2 * self.floor)

    def state(self) -> dict:
        return {"reference": self.reference, "thresholds": self.thresholds,
                "min_frames": self.min_frames,
                "every": self.every, "memory": self.memory, "quantile": self.quantile,
                "max_angle": self.max_angle, "max_shift": self.max_shift,
                "pivot": self.pivot, "aspect": self.aspect, "lag": self.lag}

    @classmethod
    def from_state(cls, state: dict) -> Mount:
        out = cls(int(state["min_frames"]), int(state["every"]), int(state["memory"]),
                  float(state["quantile"]), float(state["max_angle"]),
                  float(state["max_shift"]), ground=state.get("pivot") is not None,
                  aspect=float(state.get("aspect", 1.0)),  # saved before it: square
                  lag=int(state.get("lag", 0)))  # saved before it: every frame at once
        # a model saved before the slide was fitted has no pivot: it aligns as it did
        out.pivot = None if state.get("pivot") is None else float(state["pivot"])
        # copies: a mount made from another's state never changes the other
        out.reference = np.array(state["reference"], np.float64)
        out.thresholds = np.array(state["thresholds"], np.float64).reshape(-1, 3)
        return out


class MountTracker:
    """One deployment's view of its mount (``Mount``): the running mean frame, the move
    (the median of its last three estimates) and whether it is beyond what clean
    deployments show.

    ``judge``: compare with the fitted thresholds (off while they are being fitted).
    """

    def __init__(self, mount: Mount, judge: bool = True) -> None:
        self.mount, self.judge = mount, judge
        self.reset()

    def reset(self) -> None:
        """A new deployment: nothing seen, no move known."""
        self._waiting: deque[np.ndarray] = deque()  # this drive's frames not yet joined
        self.mean: np.ndarray | None = None
        self.frames = 0
        self.move = np.zeros(3)
        self.match = float("nan")
        self.estimated = False
        self._recent: list[np.ndarray] = []
        self._undo: tuple[np.ndarray, ...] | None = None  # the sampler of the move undone
        self._undone_move: np.ndarray | None = None

    def end_drive(self) -> None:
        """The drive ended (or a new one begins): its frames still waiting never join."""
        self._waiting.clear()

    def update(self, gray: np.ndarray) -> bool:
        """Add one grey frame (H, W) in [0, 1] of the current drive (it joins the running
        mean once ``lag`` more frames follow it); True when the move was re-estimated.
        ``frames`` counts the frames joined."""
        g = np.asarray(gray, np.float64)
        if self.mount.lag:
            self._waiting.append(g)
            if len(self._waiting) <= self.mount.lag:
                return False
            g = self._waiting.popleft()
        self.frames += 1
        if self.mean is None:
            self.mean = g.copy()
        else:
            self.mean += (g - self.mean) / min(self.frames, self.mount.memory)
        if self.frames < self.mount.min_frames or \
                (self.frames - self.mount.min_frames) % self.mount.every:
            return False
        move, self.match = align(self.mount.reference, self.mean, self.mount.max_angle,
                                 self.mount.max_shift, cache=self.mount.cache,
                                 pivot=self.mount.pivot, aspect=self.mount.aspect)
        # the median of the last three estimates: one that a passing view aliases is
        # outvoted
        self._recent = (self._recent + [move])[-3:]
        self.move = np.median(np.stack(self._recent), 0)
        self.estimated = True
        return True

    @property
    def moved(self) -> bool:
        """Whether the latest estimate is beyond clean deployments' at this stage."""
        if not (self.judge and self.estimated):
            return False
        st = self.mount.stage(self.frames)
        return bool(((np.abs(self.move) > self.mount.thresholds[st])
                     & self.mount.judged(st)).any())

    @property
    def lost(self) -> bool:
        """Whether the move is beyond what the search can find (at its edge in a part
        judged at this stage): the view no longer matches training's at any move tried."""
        if not (self.judge and self.estimated):
            return False
        st = self.mount.stage(self.frames)
        return bool(((np.abs(self.move) >= self.mount.edge - 1e-6)
                     & self.mount.judged(st)).any())

    def correction(self) -> np.ndarray | None:
        """The matrix that undoes the move (``warp``), or None while none is found."""
        if not self.moved or self.lost:
            return None
        return undo(self.move, self.mount.reference.shape, self.mount.aspect)

    def undo(self, frame: np.ndarray) -> np.ndarray:
        """``frame`` (..., H, W) with the move undone (as ``warp`` with ``correction``;
        the resampling is computed once per move found); as given while none is."""
        matrix = self.correction()
        if matrix is None:
            return frame
        if self._undone_move is None or not np.array_equal(self._undone_move, self.move):
            self._undo, self._undone_move = sampler(matrix, frame.shape[-2:]), self.move.copy()
        return sample(frame, self._undo)

    def describe(self) -> str:
        dx, dy, angle = self.move
        return f"{dx:+.1f} px sideways, {dy:+.1f} px down, {angle:+.1f} deg roll"

