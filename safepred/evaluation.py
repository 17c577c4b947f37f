"""Evaluation: a fitted monitor's answers on recorded episodes, with the truth beside them."""

from __future__ import annotations

import numpy as np
from tqdm.auto import tqdm

from safepred.data.windows import future_labels
from safepred.monitor import SafetyMonitor


def score_store(monitor: SafetyMonitor, store, images=None, progress: bool = False,
                names: list[str] | None = None) -> dict[str, np.ndarray]:
    """Every window of every episode of an episode store (or of its episodes ``names``),
    scored and labelled: each output of ``predict_episode`` concatenated over episodes
    ((N, K) per horizon, (N,) per window), with ``y`` and ``known`` (N, K), the
    failure-aware labels, and ``episode`` (N,), the episode's index in ``store.names()``
    (or ``names``; the independent unit). ``images(frames, e)`` transforms an episode's
    frames before scoring (a camera degradation)."""
    parts: dict[str, list[np.ndarray]] = {}
    names = store.names() if names is None else list(names)
    for e, name in enumerate(tqdm(names, desc="scoring", disable=not progress)):
        ep = store.load(name)
        frames = np.asarray(ep.images)
        out = monitor.predict_episode(frames if images is None else images(frames, e),
                                      np.asarray(ep.actions))
        if not out:
            continue
        ends = np.arange(monitor.window - 1, len(ep))
        out["y"], out["known"] = future_labels(np.asarray(ep.safe), monitor.horizons,
                                               monitor.label, ends,
                                               ep.meta.get("end") == "failure")
        out["episode"] = np.full(len(ends), e)
        for key, value in out.items():
            parts.setdefault(key, []).append(np.asarray(value))
    return {k: np.concatenate(v) for k, v in parts.items()}
