"""Camera degradations of recorded frames: what a real camera does that a simulator's
frames never show (too little or too much light, low contrast, sensor noise, blur, a
colour cast, haze, a bad gamma curve, motion blur, a coarse sensor, a lens's vignette).

Each family maps uint8 frames (T, H, W, 3) to uint8 frames of the same shape at a severity
1 (mild) .. 3 (severe); ``corrupt`` applies one. ``TUNING`` are the kinds the encoder's
photometric augmentation imitates, the blur a fit tries on cal (the blur its valid
input domain admits) and the motion blur the domain's sharpness measure was made to see,
and a choice may be made on them (augmentation strength, adaptation switches, how the
domain measures blur); ``HELD_OUT`` are unlike anything either does, are never used to
choose anything and are reported apart, so that robustness to them is measured, not
fitted.
``GEOMETRIC`` families move the camera instead (``adaptation.mount``): the view shifted
sideways (a yawed mount) or rolled, chosen on (``GEOMETRIC_TUNING``), and pitched or
zoomed (a new lens), held out (``GEOMETRIC_HELD_OUT``); the border that the moved camera
no longer sees is the edge repeated.
Noise is drawn from ``seed`` only, so a benchmark's frames are the same on every run.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import numpy as np

from safepred.adaptation.mount import affine, warp

#: family -> the parameter of severities 1, 2, 3
SEVERITIES: dict[str, tuple[float, float, float]] = {
    "dark": (0.3, 0.5, 0.7),         # share of the light removed
    "bright": (0.3, 0.5, 0.7),       # share of the way to white
    "contrast": (0.4, 0.6, 0.8),     # share of the contrast removed (towards the frame mean)
    "noise": (8.0, 16.0, 32.0),      # Gaussian sensor noise, sd in grey levels
    "blur": (1.0, 2.0, 3.0),         # box blur radius in pixels
    "color_cast": (0.15, 0.3, 0.45),  # red up, blue down by this share
    "haze": (0.25, 0.45, 0.65),      # blend towards a light grey
    "gamma": (1.6, 2.2, 3.0),        # x ** gamma: dark mid-tones, highlights kept
    "motion": (1.0, 2.0, 3.0),       # horizontal motion blur over 2r + 1 pixels
    "pixelate": (2.0, 3.0, 4.0),     # a sensor of 1/b the resolution: b x b blocks
    "vignette": (0.3, 0.5, 0.7),     # share of the light lost in the corners
    "shift": (0.05, 0.08, 0.12),     # the view moved sideways by this share of its width
    "roll": (5.0, 8.0, 12.0),        # the view rolled by this many degrees
    "pitch": (0.05, 0.08, 0.12),     # the view moved down by this share of its height
    "zoom": (1.08, 1.15, 1.25),      # the view magnified about its centre
}
#: the photometric families the encoder augmentation imitates (affine in intensity, or
#: noise), the blur a fit tries on cal and the motion blur that chose how the domain
#: measures sharpness (it was held out until then): a setting may be chosen on them
TUNING = ("dark", "bright", "contrast", "noise", "haze", "blur", "motion")
#: the families unlike anything the augmentation or the fit does; nothing is chosen on
#: them
HELD_OUT = ("color_cast", "gamma", "pixelate", "vignette")
#: the camera moved: chosen on (a mount's adaptation, its thresholds), and held out
GEOMETRIC_TUNING = ("shift", "roll")
GEOMETRIC_HELD_OUT = ("pitch", "zoom")
GEOMETRIC = GEOMETRIC_TUNING + GEOMETRIC_HELD_OUT


def _dark(x: np.ndarray, s: float, rng) -> np.ndarray:
    return x * (1.0 - s)


def _bright(x: np.ndarray, s: float, rng) -> np.ndarray:
    return x + (255.0 - x) * s


def _contrast(x: np.ndarray, s: float, rng) -> np.ndarray:
    mean = x.mean(axis=(1, 2, 3), keepdims=True)
    return mean + (x - mean) * (1.0 - s)


def _noise(x: np.ndarray, s: float, rng) -> np.ndarray:
    return x + rng.normal(0.0, s, x.shape)


def box_mean(x: np.ndarray, r: int, axis: int) -> np.ndarray:
    """The mean of ``x`` over a box of 2r + 1 values along ``axis`` (edges repeated)."""
    pad = [(0, 0)] * x.ndim
    pad[axis] = (r + 1, r)
    c = np.cumsum(np.pad(x, pad, mode="edge"), axis=axis)
    n, w = x.shape[axis], 2 * r + 1
    return (np.take(c, np.arange(w, w + n), axis=axis) - np.take(c, np.arange(n), axis=axis)) / w


def _blur(x: np.ndarray, s: float, rng) -> np.ndarray:
    r = int(s)  # a box is a mean along the rows of a mean along the columns
    return box_mean(box_mean(x, r, 1), r, 2)


def _motion(x: np.ndarray, s: float, rng) -> np.ndarray:
    return box_mean(x, int(s), 2)


def _pixelate(x: np.ndarray, s: float, rng) -> np.ndarray:
    b = int(s)
    h, w = x.shape[1], x.shape[2]
    hb, wb = -(-h // b), -(-w // b)
    pad = np.pad(x, ((0, 0), (0, hb * b - h), (0, wb * b - w), (0, 0)), mode="edge")
    blocks = pad.reshape(len(x), hb, b, wb, b, x.shape[3]).mean((2, 4))
    return np.repeat(np.repeat(blocks, b, 1), b, 2)[:, :h, :w]


def _vignette(x: np.ndarray, s: float, rng) -> np.ndarray:
    h, w = x.shape[1], x.shape[2]
    r2 = (np.linspace(-1, 1, h)[:, None] ** 2 + np.linspace(-1, 1, w)[None] ** 2) / 2
    return x * (1.0 - s * r2)[None, :, :, None]


def _color_cast(x: np.ndarray, s: float, rng) -> np.ndarray:
    return x * np.array([1.0 + s, 1.0, 1.0 - s])


def _haze(x: np.ndarray, s: float, rng) -> np.ndarray:
    return x * (1.0 - s) + 200.0 * s


def _gamma(x: np.ndarray, s: float, rng) -> np.ndarray:
    return 255.0 * (x / 255.0) ** s


def _moved(x: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Frames (T, H, W, 3) as a camera moved by ``matrix`` sees them."""
    return np.moveaxis(warp(np.moveaxis(x, -1, 1), matrix), 1, -1)


def _shift(x: np.ndarray, s: float, rng) -> np.ndarray:
    return _moved(x, affine(dx=s * x.shape[2], size=x.shape[1:3]))


def _roll(x: np.ndarray, s: float, rng, aspect: float = 1.0) -> np.ndarray:
    return _moved(x, affine(angle=s, size=x.shape[1:3], aspect=aspect))


def _pitch(x: np.ndarray, s: float, rng) -> np.ndarray:
    return _moved(x, affine(dy=s * x.shape[1], size=x.shape[1:3]))


def _zoom(x: np.ndarray, s: float, rng) -> np.ndarray:
    return _moved(x, affine(scale=s, size=x.shape[1:3]))


FAMILIES: dict[str, Callable[[np.ndarray, float, np.random.Generator], np.ndarray]] = {
    "dark": _dark, "bright": _bright, "contrast": _contrast, "noise": _noise,
    "blur": _blur, "color_cast": _color_cast, "haze": _haze, "gamma": _gamma,
    "motion": _motion, "pixelate": _pixelate, "vignette": _vignette,
    "shift": _shift, "roll": _roll, "pitch": _pitch, "zoom": _zoom}


def corrupt(frames: np.ndarray, family: str, severity: int, seed: int = 0,
            aspect: float = 1.0) -> np.ndarray:
    """``frames`` (T, H, W, 3) uint8 under ``family`` at ``severity`` (1..3), as uint8.
    ``aspect``: the camera picture's squeeze into the frame (``System.camera_aspect``): a
    ``roll`` turns the camera, seen through the squeeze (``adaptation.mount.affine``).

    Raises:
        ValueError: an unknown family or severity, or frames of another shape or dtype.
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown camera degradation {family!r}; choose from "
                         f"{list(FAMILIES)}")
    if severity not in (1, 2, 3):
        raise ValueError(f"severity must be 1, 2 or 3, got {severity!r}")
    x = np.asarray(frames)
    if x.dtype != np.uint8 or x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"frames must be uint8 (T, H, W, 3), got {x.dtype} {x.shape}")
    fn = partial(_roll, aspect=aspect) if family == "roll" else FAMILIES[family]
    out = fn(x.astype(np.float64), SEVERITIES[family][severity - 1], np.random.default_rng(seed))
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
