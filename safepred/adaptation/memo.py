"""MEMO test-time adaptation of a safety evaluator (marginal entropy minimisation).

For one input: B stochastic augmentations, the mean predicted P(safe) over them, its
Bernoulli entropy as the loss, ``steps`` gradient steps on the chosen parameters, then the
prediction on the un-augmented input. Episodic by default: the weights are restored after
every sample, so adaptation never leaks from one input to the next.

Image augmentations (written in torch, inputs (3, H, W) in [0, 1]): autocontrast,
equalize, rotation, solarize, shear, translation, posterize — one drawn per view.
Latent augmentations, the latent-space equivalent for evaluators on latents (n, D):
Gaussian jitter scaled by each dimension's spread, a random gain per dimension, and
dropout of whole dimensions — perturbations of the representation that, like the image
ones, change low-level detail but not which state it encodes.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn


def _affine(x: torch.Tensor, angle: float = 0.0, shear: float = 0.0, tx: float = 0.0,
            ty: float = 0.0) -> torch.Tensor:
    a, s = math.radians(angle), math.radians(shear)
    theta = torch.tensor([[math.cos(a), -math.sin(a + s), tx],
                          [math.sin(a), math.cos(a + s), ty]], dtype=x.dtype)[None]
    grid = F.affine_grid(theta, [1, *x.shape], align_corners=False)
    return F.grid_sample(x[None], grid, padding_mode="border", align_corners=False)[0]


def autocontrast(x: torch.Tensor) -> torch.Tensor:
    lo = x.amin(dim=(1, 2), keepdim=True)
    hi = x.amax(dim=(1, 2), keepdim=True)
    return torch.where(hi > lo, (x - lo) / (hi - lo).clamp_min(1e-6), x)


def equalize(x: torch.Tensor) -> torch.Tensor:
    q = (x * 255).round().long().clamp(0, 255)
    out = torch.empty_like(x)
    for c in range(x.shape[0]):
        hist = torch.bincount(q[c].flatten(), minlength=256).float()
        cdf = hist.cumsum(0)
        cdf = (cdf - cdf[cdf > 0][0]) / (cdf[-1] - cdf[cdf > 0][0]).clamp_min(1)
        out[c] = cdf.clamp(0, 1)[q[c]]
    return out


def solarize(x: torch.Tensor, threshold: float) -> torch.Tensor:
    return torch.where(x >= threshold, 1 - x, x)


def posterize(x: torch.Tensor, bits: int) -> torch.Tensor:
    levels = 2**bits
    return torch.floor(x * levels).clamp(max=levels - 1) / (levels - 1)


IMAGE_OPS = ("autocontrast", "equalize", "rotate", "solarize", "shear", "translate", "posterize")


def augment_image(x: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """One random augmentation of an image (3, H, W) in [0, 1]."""

    def u(lo: float, hi: float) -> float:
        return lo + (hi - lo) * float(torch.rand((), generator=generator))

    op = IMAGE_OPS[int(torch.randint(len(IMAGE_OPS), (), generator=generator))]
    if op == "autocontrast":
        return autocontrast(x)
    if op == "equalize":
        return equalize(x)
    if op == "rotate":
        return _affine(x, angle=u(-15, 15))
    if op == "solarize":
        return solarize(x, u(0.5, 1.0))
    if op == "shear":
        return _affine(x, shear=u(-15, 15))
    if op == "translate":
        return _affine(x, tx=u(-0.15, 0.15), ty=u(-0.15, 0.15))
    return posterize(x, int(u(3, 7)))


def augment_latent(z: torch.Tensor, generator: torch.Generator | None = None,
                   jitter: float = 0.1, gain: float = 0.1, drop: float = 0.1,
                   scale: torch.Tensor | None = None) -> torch.Tensor:
    """One random augmentation of latents (..., D): jitter, per-dimension gain, dropout.

    ``scale``: each dimension's spread (D,) that the jitter is a share of; None: the spread
    of ``z`` itself (a poor estimate for the few latents of one window)."""
    flat = z.reshape(-1, z.shape[-1])
    if scale is None:
        scale = flat.std(0, unbiased=False) if len(flat) > 1 else flat.abs().mean().expand(
            z.shape[-1])
    noise = torch.randn(z.shape, generator=generator) * jitter * scale.clamp_min(1e-3)
    g = 1 + gain * (2 * torch.rand(z.shape[-1], generator=generator) - 1)
    keep = (torch.rand(z.shape[-1], generator=generator) >= drop).float()
    return (z + noise) * g * keep


def marginal_entropy(logits: torch.Tensor) -> torch.Tensor:
    """Bernoulli entropy of the mean P(safe) over augmented views (logits (B,) or (B, 1))."""
    p = torch.sigmoid(logits.reshape(-1)).mean().clamp(1e-6, 1 - 1e-6)
    return -(p * p.log() + (1 - p) * (1 - p).log())


class MEMO:
    """Per-sample test-time adaptation of ``model`` (input -> logit of P(safe)).

    Args:
        model: the evaluator (e.g. ``CNNEvaluator`` or ``LatentEvaluator``).
        augment: one random view of one input (``augment_image`` or ``augment_latent``).
        views: B, augmented views per sample.
        lr, steps: the adaptation's SGD step size and number of steps.
        adapt: ``all`` parameters or only ``norm`` layers (BatchNorm/LayerNorm affine).
        episodic: restore the weights after each sample.
    """

    def __init__(self, model: nn.Module, augment: Callable = augment_image, views: int = 16,
                 lr: float = 5e-3, steps: int = 1, adapt: Literal["all", "norm"] = "all",
                 episodic: bool = True, seed: int = 0) -> None:
        self.model, self.augment, self.views = model, augment, views
        self.lr, self.steps, self.adapt, self.episodic = lr, steps, adapt, episodic
        self.generator = torch.Generator().manual_seed(seed)
        self._state = copy.deepcopy(model.state_dict())

    def parameters(self) -> list[nn.Parameter]:
        if self.adapt == "all":
            return list(self.model.parameters())
        norms = (nn.BatchNorm1d, nn.BatchNorm2d, nn.LayerNorm, nn.GroupNorm)
        return [p for m in self.model.modules() if isinstance(m, norms) for p in m.parameters()]

    def adapt_and_predict(self, x: torch.Tensor) -> torch.Tensor:
        """P(safe) of one input after adapting on its augmented views."""
        self.model.eval()  # normalisation statistics stay those of training
        params = self.parameters()
        flags = [q.requires_grad for q in params]
        for q in params:
            q.requires_grad_(True)  # a frozen (already trained) stage adapts all the same
        opt = torch.optim.SGD(params, lr=self.lr)
        for _ in range(self.steps):
            views = torch.stack([self.augment(x, self.generator) for _ in range(self.views)])
            loss = marginal_entropy(self.model(views))
            opt.zero_grad()
            loss.backward()
            opt.step()
        for q, flag in zip(params, flags, strict=True):
            q.requires_grad_(flag)
        with torch.no_grad():
            p = torch.sigmoid(self.model(x[None]).reshape(-1))[0]
        if self.episodic:
            self.model.load_state_dict(self._state)
        return p

    def predict(self, xs: torch.Tensor) -> torch.Tensor:
        """P(safe) of each input in ``xs``, adapting per sample."""
        return torch.stack([self.adapt_and_predict(x) for x in xs])


def window_entropy(logits: torch.Tensor) -> torch.Tensor:
    """The summed Bernoulli entropy, over horizons, of the mean P(safe) over views
    (logits (B, K))."""
    p = torch.sigmoid(logits).mean(0).clamp(1e-6, 1 - 1e-6)
    return -(p * p.log() + (1 - p) * (1 - p).log()).sum()


class WindowMEMO:
    """MEMO in the monitor's loop: the head of a predictor with an encoder adapted, for one
    window of latents at a time, on ``views`` augmented copies of that window (each frame's
    latent jittered, scaled per dimension by ``scale``, the spread of the latents the monitor
    was fitted on), then the window's own logits, then the head's weights restored. The
    encoder is never touched (``NormAdaptation`` adapts its statistics); every parameter
    outside it is (the forecaster and evaluator of a composite predictor, the sequence model
    and head of a monolithic one). Cost per window: one forward and backward pass of the head
    over ``views`` windows per step, one forward pass over the window.
    """

    def __init__(self, predictor: nn.Module, views: int = 8, lr: float = 5e-3, steps: int = 1,
                 scale: torch.Tensor | None = None, seed: int = 0) -> None:
        if views < 2 or steps < 1 or not lr > 0:
            raise ValueError(f"MEMO needs views >= 2, steps >= 1 and lr > 0, got {views}, "
                             f"{steps}, {lr}")
        self.predictor, self.views, self.lr, self.steps = predictor, views, lr, steps
        self.scale, self.seed = scale, seed
        self.generator = torch.Generator()
        encoder = {id(p) for p in predictor.encoder.parameters()} \
            if predictor.encoder is not None else set()
        self.params = [p for p in predictor.parameters() if id(p) not in encoder]
        if not self.params:
            raise ValueError(f"{type(predictor).__name__} has no head to adapt")

    def logits(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Logits (1, K) of one window (latents (1, m, D), actions (1, m, A)) after adapting
        the head on its augmented views; the head's weights are as before on return. The
        views are drawn from ``seed`` afresh for every window, so a window always gets the
        same answer, whatever was scored before it."""
        self.generator.manual_seed(self.seed)
        saved = [p.detach().clone() for p in self.params]
        flags = [p.requires_grad for p in self.params]
        opt = torch.optim.SGD(self.params, lr=self.lr)
        try:
            with torch.enable_grad():
                for p in self.params:
                    p.requires_grad_(True)
                for _ in range(self.steps):
                    views = torch.stack([augment_latent(latents[0], self.generator,
                                                        scale=self.scale)
                                         for _ in range(self.views)])
                    loss = window_entropy(self.predictor.forward_latents(
                        views, actions.expand(self.views, -1, -1)))
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
            with torch.no_grad():
                return self.predictor.forward_latents(latents, actions)
        finally:
            with torch.no_grad():
                for p, value, flag in zip(self.params, saved, flags, strict=True):
                    p.copy_(value)
                    p.grad = None
                    p.requires_grad_(flag)
