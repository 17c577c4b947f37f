"""The checks a monitor makes of its inputs before any network reads them: frames of the
right shape and range, finite actions of the right shape, and, per window, the reason its
last step outside the valid input domain gives (numpy alone, as ``MonitorLoop``)."""

from __future__ import annotations

import numpy as np

from safepred.adaptation.domain import InputDomain, spread, still_runs
from safepred.adaptation.mount import MountTracker
from safepred.errors import DataError


def checked_windows(images: np.ndarray, window: int, image_size: int) -> np.ndarray:
    """Validated windows of frames (B, m, 3, H, W) float32 in [0, 1]: uint8 0..255, or float in
    [0, 1]."""
    x = np.asarray(images)
    want = (window, image_size, image_size, 3)
    if x.ndim != 5 or x.shape[1:] != want:
        if x.ndim == 5 and x.shape[1] != window:
            fix = f"each window holds the last {window} frames of a drive"
        elif x.ndim == 5 and x.shape[4] != 3:
            fix = "frames are RGB, channels last (H, W, 3)"
        elif x.ndim == 5:
            fix = f"resize frames to {image_size}x{image_size}"
        else:
            fix = "a batch of windows: (windows, frames, height, width, 3)"
        raise DataError(f"images must have shape (B, {', '.join(map(str, want))}), got "
                        f"{x.shape}; {fix}")
    return scaled(x).transpose(0, 1, 4, 2, 3)


def scaled(x: np.ndarray) -> np.ndarray:
    """Frames as float32 in [0, 1] (uint8 divided by 255; floats checked)."""
    if x.dtype == np.uint8:
        return np.divide(x, np.float32(255.0), dtype=np.float32)
    if not np.issubdtype(x.dtype, np.floating):
        raise DataError(f"images must be uint8 (0..255) or float in [0, 1], got dtype "
                        f"{x.dtype}; convert with images.astype(np.uint8)")
    if not np.isfinite(x).all():
        raise DataError("images contain NaN or inf")
    if x.size and (x.min() < 0.0 or x.max() > 1.0):
        raise DataError(f"float images must lie in [0, 1], got values in [{x.min():.3g}, "
                        f"{x.max():.3g}]; pass uint8 frames or divide by 255")
    return np.array(x, np.float32)


def checked_actions(actions: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Validated finite float32 actions of ``shape`` (a copy: inputs may be read-only)."""
    try:
        a = np.array(actions, np.float32)
    except (TypeError, ValueError) as exc:
        raise DataError(f"actions must be numbers, got {actions!r:.80}") from exc
    if a.shape != shape:
        want = ", ".join(map(str, shape))
        if len(shape) == 3 and a.ndim == 3 and a.shape[1:] == shape[1:]:
            raise DataError(f"actions must have shape ({want}): one row per window of "
                            f"images ({shape[0]}), got {a.shape[0]}")
        raise DataError(f"actions must have shape ({want}), got {a.shape}")
    if not np.isfinite(a).all():
        raise DataError("actions contain NaN or inf; a monitor never scores a window "
                        "whose actions are unknown")
    return a


def window_reasons(why: np.ndarray, m: int) -> np.ndarray:
    """Per window of ``m`` steps of ``why`` (n,), the reason of its last step outside
    the domain ("" where every step is inside)."""
    out = np.full(len(why) - m + 1, "", dtype=object)
    last = ""
    seen = -1
    for t, w in enumerate(why):
        if w:
            last, seen = w, t
        if t >= m - 1 and seen > t - m:
            out[t - m + 1] = last
    return out


def window_stills(images: np.ndarray) -> np.ndarray:
    """How many identical frames in a row end at each frame of each window (B, m)."""
    x = np.asarray(images)
    return np.stack([still_runs(w) for w in x]) if len(x) else np.zeros((0, 0))


def in_domain(domain: InputDomain | None, gray: np.ndarray, actions: np.ndarray,
              adapted: bool = False, still: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Per step (n,), why its frame (grey, (n, H, W) in [0, 1]: its mean intensity,
    ``sharpness`` and contrast; ``still``: how many identical frames in a row end at
    it) or action lies outside the valid input ``domain`` ("" inside; its mean
    intensity, ``sharpness`` and ``spread`` are judged), and the
    actions clipped into it; ``adapted``: the frame is encoded with normalisation
    adapted to the stream (``step`` only), which accepts a wider range of exposure."""
    # a model without a fitted domain still refuses a uniform frame, a frozen camera
    domain = domain or InputDomain()
    g = np.asarray(gray).reshape(-1, *np.shape(gray)[-2:])
    flat = actions.reshape(-1, actions.shape[-1])
    judged = domain.judges_blur or domain.judges_features
    sharp = domain.frame_sharpness(g) if judged else None
    why = domain.reasons(g.mean((1, 2)), flat, adapted, sharp, spread(g))
    clipped = np.asarray(domain.clip(flat), np.float32).reshape(actions.shape)
    if still is not None:
        limit = domain.frozen_after
        frozen = (np.asarray(still).reshape(-1) > limit) & (why == "")
        why[frozen] = f"camera frozen (more than {limit} identical frames)"
    return why, clipped


def check_frame(tracker: MountTracker, mode: str, x: np.ndarray) -> tuple[np.ndarray, str]:
    """One frame (3, S, S) in [0, 1] through a deployment's mount check under ``mode``
    (``monitor.mount``): the tracker sees it as the camera took it; returns the frame
    the encoder gets (the move undone under ``adapt``) and why the answer is an alarm
    ("" when it is not)."""
    tracker.update(x.mean(0))
    if tracker.lost:
        return x, (f"camera moved beyond what the monitor can undo ({tracker.describe()}): "
                   f"re-mount the camera or retrain")
    if not tracker.moved:
        return x, ""
    if mode == "detect":
        return x, (f"camera moved since training ({tracker.describe()}): re-mount it, or "
                   f"set monitor.mount: adapt to undo the move")
    return np.clip(tracker.undo(x), 0.0, 1.0).astype(np.float32), ""


def check_drive(tracker: MountTracker, mode: str, frames: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A drive's frames (T, S, S, 3) through ``check_frame`` one by one, as ``step`` sees
    them: the frames the encoder gets (as given where no move was undone, else float in
    [0, 1]), each one's reason, the move (T, 3) and whether it was beyond clean
    deployments' (T,). The drive is one of its own: its last frames never join the
    tracker's mean (``MountTracker.end_drive``)."""
    tracker.end_drive()
    x = scaled(frames)
    why = np.full(len(frames), "", dtype=object)
    moves, moved = np.zeros((len(frames), 3)), np.zeros(len(frames), bool)
    undone = False
    for i in range(len(x)):
        f = x[i].transpose(2, 0, 1)
        g, why[i] = check_frame(tracker, mode, f)
        if g is not f:
            x[i], undone = g.transpose(1, 2, 0), True
        moves[i], moved[i] = tracker.move, tracker.moved
    tracker.end_drive()
    return (x if undone else frames), why.astype(str), moves, moved
