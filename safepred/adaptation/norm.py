"""Test-time adaptation of an encoder's normalisation statistics from the stream of frames.

An encoder with batch norm standardises each layer's features with the mean and variance
of its training frames. Under a shift (a darker camera, another palette) those statistics
no longer fit, and every later layer sees features it never saw. ``NormAdaptation``
re-estimates them from the frames the monitor sees, as an exponential moving average
(``momentum`` per batch of ``batch`` frames: ``push`` collects frames and steps once the
batch is full, so the cost is one extra encoding per frame and the statistics include the
spread between frames), with no label and no gradient; the weights themselves are never
touched. ``reset`` restores the fitted statistics (a new deployment), and ``restore``
hands the encoder back exactly as it was.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn


class NormAdaptation:
    """Running batch-norm statistics of ``encoder`` tracked on the stream (module doc)."""

    def __init__(self, encoder: nn.Module, momentum: float = 0.1, batch: int = 8) -> None:
        if not 0 < momentum <= 1 or batch < 1:
            raise ValueError(f"momentum must be in (0, 1] and batch >= 1, got {momentum}, "
                             f"{batch}")
        self.encoder, self.momentum, self.batch = encoder, float(momentum), int(batch)
        self._buffer: list[torch.Tensor] = []
        self.layers = [m for m in encoder.modules()
                       if isinstance(m, nn.modules.batchnorm._BatchNorm)
                       and m.track_running_stats]
        if not self.layers:
            raise ValueError(f"{type(encoder).__name__} has no batch norm to adapt")
        self._fitted = self._statistics()
        self.frames = 0

    def push(self, frame: torch.Tensor) -> None:
        """Collect one frame (3, S, S); a full batch of them moves the statistics."""
        self._buffer.append(frame)
        if len(self._buffer) >= self.batch:
            frames, self._buffer = torch.stack(self._buffer), []  # spent, even on an error
            self.observe(frames)

    @torch.no_grad()
    def observe(self, images: torch.Tensor) -> None:
        """Move the statistics towards those of ``images`` (B, 3, S, S) (one step per call;
        a single frame's statistics are over its pixels)."""
        saved = [(m.training, m.momentum) for m in self.layers]
        try:
            for m in self.layers:
                m.train()
                m.momentum = self.momentum
            self.encoder.encode(images)
        finally:
            for m, (mode, momentum) in zip(self.layers, saved, strict=True):
                m.train(mode)
                m.momentum = momentum
        self.frames += len(images)

    def _statistics(self) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """A copy of every layer's running mean, variance and batch count."""
        return [(m.running_mean.clone(), m.running_var.clone(), m.num_batches_tracked.clone())
                for m in self.layers]

    def _load(self, statistics) -> None:
        for m, (mean, var, count) in zip(self.layers, statistics, strict=True):
            m.running_mean.copy_(mean)
            m.running_var.copy_(var)
            m.num_batches_tracked.copy_(count)

    def reset(self) -> None:
        """The fitted statistics again (what ``restore`` also does)."""
        self._load(self._fitted)
        self.frames = 0
        self._buffer.clear()

    restore = reset

    @contextmanager
    def fitted(self) -> Iterator[None]:
        """Within the block the encoder has its fitted statistics (to save it), after it
        the adapted ones again."""
        adapted, frames = self._statistics(), self.frames
        self._load(self._fitted)
        try:
            yield
        finally:
            self._load(adapted)
            self.frames = frames
