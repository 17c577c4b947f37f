"""Image encoders E: a VAE (continuous latents) and a VQ-VAE (discrete codes).

With ``augment`` > 0 an encoder trains for frames that a camera got wrong: half of each
batch is photometrically perturbed (``photometric``: exposure, offset, contrast, sensor
noise) and must still be reconstructed as the clean frame, its latent pulled to the clean
frame's (a consistency term). The stages after it read latents of clean frames, so a
degraded frame in the loop lands where they were trained. With ``colour`` > 0 the
perturbed half also gets a random affine map of its colours (``recolour``: a channel mix
around the identity, sometimes permuted, and an offset per channel): what another track
palette or another camera's colour response looks like, so the latent learns the scene's
layout rather than its colours. With ``geometric`` > 0 the perturbed half is also seen
through a camera moved on its mount (``remount``: turned sideways and rolled), so the
latent reads where the car is, not where the camera points. With ``frames="structure"``
a VAE sees no colours at all: it encodes and reconstructs the frame's thin bright
structures (``structure``: lane lines, markings), which keep their place whatever the
palette, exposure or contrast; with ``frames="levels"`` it reads each frame with its
channels stretched to span 0..1 (``levels``), so a darker, hazier, flatter or
colour-cast camera gives the frame it was trained on.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import nn

from safepred.models.spec import buildable


def _conv_stack(channels: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    c_in = 3
    for c in channels:
        layers += [nn.Conv2d(c_in, c, 4, stride=2, padding=1), nn.BatchNorm2d(c), nn.ReLU()]
        c_in = c
    return nn.Sequential(*layers)


def _deconv_stack(channels: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    rev = list(reversed(channels))
    for c_in, c_out in zip(rev[:-1], rev[1:], strict=True):
        layers += [nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1), nn.BatchNorm2d(c_out),
                   nn.ReLU()]
    layers += [nn.ConvTranspose2d(rev[-1], 3, 4, stride=2, padding=1), nn.Sigmoid()]
    return nn.Sequential(*layers)


#: the frame views an encoder can read: the frame itself, its thin bright structures, or
#: its levels stretched per channel
FRAMES = ("rgb", "structure", "levels")

#: FRAMES that carry no exposure: the valid input domain admits any mean intensity but
#: nearly black or white (``InputDomain.fit(exposure_free=True)``)
EXPOSURE_FREE = ("structure", "levels")


def structure(x: torch.Tensor, size: int = 7) -> torch.Tensor:
    """The thin bright structures of images (B, 3, S, S) in [0, 1], as (B, 3, S, S) in
    [0, 1): the grey level's white top-hat (the grey level minus its morphological opening
    by a ``size`` square: what is brighter than its surroundings and narrower than
    ``size`` pixels, such as lane lines; flat regions and steps between them give 0),
    divided by its root mean square over the frame and squashed by tanh. Exposure,
    contrast and the colours of road, grass and sky cancel; where the lines lie stays."""
    grey = x.mean(1, keepdim=True)
    pad = size // 2
    opened = F.max_pool2d(-F.max_pool2d(-grey, size, 1, pad), size, 1, pad)
    hat = (grey - opened).clamp(min=0)
    rms = hat.pow(2).mean((2, 3), keepdim=True).sqrt()
    return torch.tanh(hat / (3 * rms + 0.01)).expand(-1, 3, -1, -1)


def levels(x: torch.Tensor, share: float = 0.01) -> torch.Tensor:
    """Images (B, 3, S, S) in [0, 1] with each channel stretched ("auto levels"): the
    value below which its darkest ``share`` of pixels lie maps to 0, the one above which
    its brightest share lie to 1, clipped. Any affine map of each channel (a camera's
    gain, offset, contrast, haze, colour cast, as long as nothing saturates) cancels;
    shapes and the order of colours stay. A frame whose extremes already span 0..1 (a
    white field with a black cart) is left as it is. The quantiles are top-k values, which
    export to ONNX."""
    b, c = x.shape[:2]
    flat = x.reshape(b, c, -1)
    k = max(1, round(share * flat.shape[-1]))
    hi = flat.topk(k, -1).values[..., -1:]
    lo = -(-flat).topk(k, -1).values[..., -1:]
    return ((flat - lo) / (hi - lo).clamp(min=1e-3)).clamp(0, 1).reshape_as(x)


def photometric(x: torch.Tensor, strength: float, share: float = 0.5) -> torch.Tensor:
    """Images (B, 3, S, S) in [0, 1], a random ``share`` of them perturbed: exposure gain
    in [e^-s, e^s], an offset in [-s/2, s/2], contrast cut by up to s, Gaussian noise of sd
    up to s/10 (s = ``strength``); one draw per image, the same for its three channels."""
    b = x.shape[0]

    def draw() -> torch.Tensor:
        return torch.rand(b, 1, 1, 1, device=x.device, dtype=x.dtype)

    mean = x.mean((1, 2, 3), keepdim=True)
    y = mean + (x - mean) * (1 - strength * draw())
    y = y * torch.exp(strength * (2 * draw() - 1)) + strength * (draw() - 0.5)
    y = (y + torch.randn_like(x) * (strength / 10) * draw()).clamp(0, 1)
    return torch.where(draw() < share, y, x)


def recolour(x: torch.Tensor, strength: float, share: float = 0.5) -> torch.Tensor:
    """Images (B, 3, S, S) in [0, 1], a random ``share`` of them through a random affine
    colour map y = M x + b: M the identity plus Gaussian entries of sd ``strength`` / 2,
    its rows permuted with probability ``strength`` / 2 (at most 1/2), b uniform in
    +-``strength`` / 4 per channel; one draw per image."""
    b = x.shape[0]
    eye = torch.eye(3, device=x.device, dtype=x.dtype).expand(b, 3, 3)
    mix = eye + torch.randn(b, 3, 3, device=x.device, dtype=x.dtype) * (strength / 2)
    permute = torch.rand(b, device=x.device) < min(strength / 2, 0.5)
    if permute.any():
        order = torch.argsort(torch.rand(int(permute.sum()), 3, device=x.device), 1)
        mix[permute] = torch.gather(mix[permute], 1, order[..., None].expand(-1, 3, 3))
    offset = (torch.rand(b, 3, 1, 1, device=x.device, dtype=x.dtype) - 0.5) * (strength / 2)
    y = (torch.einsum("bij,bjhw->bihw", mix, x) + offset).clamp(0, 1)
    keep = torch.rand(b, 1, 1, 1, device=x.device) >= share
    return torch.where(keep, x, y)


def moved(x: torch.Tensor, dx: torch.Tensor, angle: torch.Tensor,
          aspect: float = 1.0) -> torch.Tensor:
    """Images (B, 3, H, W) as a camera moved by ``dx`` pixels sideways and rolled by
    ``angle`` degrees about the centre (each (B,)) sees them: the move of
    ``adaptation.mount.affine(dx, 0, angle, aspect=aspect)`` (a camera whose picture is
    squeezed into the frame by ``aspect`` rolls in its own pixels), bilinear, the border
    repeated."""
    b, _, h, w = x.shape
    t = torch.deg2rad(angle.to(x.dtype))
    cos, sin, zero, one = t.cos(), t.sin(), torch.zeros_like(t), torch.ones_like(t)
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    # the forward move in pixel coordinates (x, y): p' = R (p - c) + c + (dx, 0), with
    # R = D rot D^-1, D = diag(1, aspect)
    r01, r10 = -sin / aspect, aspect * sin
    fwd = torch.stack([torch.stack([cos, r01, cx - cos * cx - r01 * cy + dx.to(x.dtype)], -1),
                       torch.stack([r10, cos, cy - r10 * cx - cos * cy], -1),
                       torch.stack([zero, zero, one], -1)], 1)
    # grid_sample reads the source at normalised coordinates: n = (2 p + 1) / size - 1
    norm = x.new_tensor([[2.0 / w, 0.0, 1.0 / w - 1.0], [0.0, 2.0 / h, 1.0 / h - 1.0],
                         [0.0, 0.0, 1.0]])
    theta = (norm @ torch.linalg.inv(fwd) @ torch.linalg.inv(norm))[:, :2]
    grid = F.affine_grid(theta, [b, x.shape[1], h, w], align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)


def remount(x: torch.Tensor, strength: float, share: float = 0.5,
            aspect: float = 1.0) -> torch.Tensor:
    """Images (B, 3, S, S) in [0, 1], a random ``share`` of them seen through a camera
    moved on its mount: turned sideways by up to ``strength`` of the width and rolled by
    up to 100 ``strength`` degrees (uniform, either way; one draw per image), as the
    geometric families ``shift`` and ``roll`` move it (the roll the camera's, through its
    ``aspect``). Pitch and zoom are left out: they are the held-out families."""
    b = x.shape[0]

    def draw() -> torch.Tensor:
        return (2 * torch.rand(b, device=x.device, dtype=x.dtype) - 1) * strength

    y = moved(x, draw() * x.shape[-1], draw() * 100.0, aspect).clamp(0, 1)
    keep = torch.rand(b, 1, 1, 1, device=x.device) >= share
    return torch.where(keep, x, y)


class Remounted:
    """An encoder whose ``geometric`` training rolls frames as its camera rolls:
    ``camera_aspect`` is the camera's squeeze into the frame (``System.camera_aspect``),
    which the fit sets from the store's system (1: square). It is part of the module's
    repr, and so of the encoder stage's key, where it is not 1."""

    camera_aspect: float = 1.0

    def extra_repr(self) -> str:
        return "" if self.camera_aspect == 1.0 else f"camera_aspect={self.camera_aspect:.6g}"


def photometric_range(intensity: tuple[float, float], strength: float
                      ) -> tuple[float, float]:
    """The range of mean intensity that ``photometric`` gives frames whose mean
    intensities span ``intensity`` (what an augmented encoder was trained on; contrast
    and noise leave the mean where it was)."""
    lo, hi = intensity
    if strength <= 0:
        return lo, hi
    return (max(0.0, lo * math.exp(-strength) - strength / 2),
            min(1.0, hi * math.exp(strength) + strength / 2))


def _augmented(encoder: nn.Module, x: torch.Tensor, force: bool = False) -> torch.Tensor:
    """The encoder's training inputs: ``x`` perturbed (photometric, colour and mount)
    when it trains with ``augment``, ``colour`` or ``geometric`` (or ``force``: what the
    domain is fitted on)."""
    if not (encoder.training or force):
        return x
    colour, geometric = getattr(encoder, "colour", 0.0), getattr(encoder, "geometric", 0.0)
    if encoder.augment <= 0 and colour <= 0 and geometric <= 0:
        return x
    y = photometric(x, encoder.augment, share=1.0) if encoder.augment > 0 else x
    y = recolour(y, colour, share=1.0) if colour > 0 else y
    y = remount(y, geometric, share=1.0, aspect=getattr(encoder, "camera_aspect", 1.0)) \
        if geometric > 0 else y
    keep = torch.rand(x.shape[0], 1, 1, 1, device=x.device) >= 0.5
    return torch.where(keep, x, y)


@torch.no_grad()
def augmented_intensities(encoder: nn.Module, frames: torch.Tensor, draws: int = 4
                          ) -> torch.Tensor:
    """Mean intensities of ``frames`` (B, 3, S, S) as the encoder's augmentation perturbs
    them in training, ``draws`` times each: the exposure an augmented encoder was trained
    on (empty without augmentation)."""
    if encoder.augment <= 0 and getattr(encoder, "colour", 0.0) <= 0:
        return frames.new_zeros(0)
    return torch.cat([_augmented(encoder, frames, force=True).mean((1, 2, 3))
                      for _ in range(draws)])


@torch.no_grad()
def _clean_target(encoder: nn.Module, fn, x: torch.Tensor) -> torch.Tensor:
    """``fn(x)`` in eval mode: the clean frames' latents as a fixed target, computed without
    moving the batch-norm statistics (which must stay those of the batches trained on)."""
    encoder.eval()
    try:
        return fn(x)
    finally:
        encoder.train()


def state_loss(latents: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """State supervision: the squared error of the latent's first S coordinates against
    the frame's standardized true state (S,), summed over the state, mean over the batch.

    Privileged information at training time only: the latent is made to carry what the
    simulator knows (a pole angle a few pixels wide that reconstruction barely weighs), and
    at run time the encoder still reads frames alone."""
    s = state.shape[-1]
    if s > latents.shape[-1]:
        raise ValueError(f"state supervision needs a latent of at least {s} values (the "
                         f"recorded state), got {latents.shape[-1]}")
    return (latents[:, :s] - state).pow(2).sum(1).mean()


def _add_state_loss(encoder: nn.Module, out: dict[str, torch.Tensor], latents: torch.Tensor,
                    state: torch.Tensor | None) -> None:
    if encoder.state_weight <= 0:
        return
    if state is None:
        raise ValueError("state_weight > 0 needs the true states in the batch: a store that "
                         "records them (a simulator's), not tubs")
    out["state"] = state_loss(latents, state)
    out["loss"] = out["loss"] + encoder.state_weight * out["state"]


@buildable
class VAE(Remounted, nn.Module):
    """4 conv layers + 2 linear (mean, log-variance) to a latent of ``latent_dim``; the decoder
    mirrors it with transposed convolutions. Images are (B, 3, S, S) in [0, 1].

    Loss: reconstruction MSE (summed over pixels, the paper's lambda2 = pixel count) +
    ``kl_weight`` * KL (lambda1) [+ ``state_weight`` * state supervision, see
    ``state_loss``]. ``frames``: what it reads and reconstructs (``FRAMES``): the frame,
    its thin bright structures (``structure``) or its levels stretched per channel
    (``levels``).
    """

    def __init__(self, image_size: int = 64, latent_dim: int = 32,
                 channels: tuple[int, ...] = (32, 64, 128, 256), kl_weight: float = 1.0,
                 augment: float = 0.0, colour: float = 0.0, state_weight: float = 0.0,
                 frames: str = "rgb", geometric: float = 0.0) -> None:
        super().__init__()
        if frames not in FRAMES:
            raise ValueError(f"VAE frames must be one of {list(FRAMES)}, got {frames!r}")
        self.frames = frames
        self.state_weight = float(state_weight)
        if image_size % 16:
            raise ValueError(f"VAE image_size must be a multiple of 16, got {image_size}")
        self.image_size, self.latent_dim, self.kl_weight = image_size, latent_dim, kl_weight
        self.augment, self.colour = float(augment), float(colour)
        self.geometric = float(geometric)
        self.channels = tuple(channels)
        self.grid = image_size // 16
        flat = channels[-1] * self.grid**2
        self.enc = _conv_stack(self.channels)
        self.mu = nn.Linear(flat, latent_dim)
        self.logvar = nn.Linear(flat, latent_dim)
        self.fc_dec = nn.Linear(latent_dim, flat)
        self.dec = _deconv_stack(self.channels)

    def view(self, x: torch.Tensor) -> torch.Tensor:
        """What the encoder reads of images (B, 3, S, S): themselves, their structures or
        their stretched levels."""
        if self.frames == "structure":
            return structure(x)
        return levels(x) if self.frames == "levels" else x

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Deterministic latent (the posterior mean) of images (B, 3, S, S)."""
        return self.mu(self.enc(self.view(x)).flatten(1))

    def encode_with_codes(self, x: torch.Tensor) -> tuple[torch.Tensor, None]:
        """Latents of images and their discrete codes (a VAE has none): what the latent
        cache stores for the stages that read latents."""
        return self.encode(x), None

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        h = self.fc_dec(z).view(-1, self.channels[-1], self.grid, self.grid)
        return self.dec(h)

    def forward(self, x: torch.Tensor):
        h = self.enc(self.view(x)).flatten(1)
        mu, logvar = self.mu(h), self.logvar(h).clamp(-10, 10)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp() if self.training else mu
        return self.decode(z), mu, logvar

    def loss(self, x: torch.Tensor, state: torch.Tensor | None = None
             ) -> dict[str, torch.Tensor]:
        inputs = _augmented(self, x)
        recon, mu, logvar = self(inputs)
        rec = F.mse_loss(recon, self.view(x), reduction="sum") / len(x)
        kl = -0.5 * torch.sum(1 + logvar - mu.pow(2) - logvar.exp()) / len(x)
        out = {"loss": rec + self.kl_weight * kl, "recon": rec, "kl": kl}
        _add_state_loss(self, out, mu, state)
        if inputs is not x:
            clean = _clean_target(self, self.encode, x)
            out["consistency"] = (mu - clean).pow(2).sum(1).mean()
            out["loss"] = out["loss"] + out["consistency"]
        return out


@buildable
class VQVAE(Remounted, nn.Module):
    """A VQ-VAE whose latent is ``tokens`` code vectors from a codebook of ``codebook_size``.

    The flat latent (tokens * code_dim values, 32 by default) is the concatenation of the
    chosen codebook vectors; ``codes`` gives the discrete indices the VQ-Transformer
    forecasts. Straight-through gradients; loss = reconstruction + codebook + beta * commitment
    [+ ``state_weight`` * state supervision of the vectors before quantization].
    """

    def __init__(self, image_size: int = 64, tokens: int = 4, code_dim: int = 8,
                 codebook_size: int = 64, channels: tuple[int, ...] = (32, 64, 128, 256),
                 beta: float = 0.25, augment: float = 0.0, colour: float = 0.0,
                 state_weight: float = 0.0, geometric: float = 0.0) -> None:
        super().__init__()
        self.state_weight = float(state_weight)
        if image_size % 16:
            raise ValueError(f"VQVAE image_size must be a multiple of 16, got {image_size}")
        self.augment, self.colour = float(augment), float(colour)
        self.geometric = float(geometric)
        self.image_size, self.tokens, self.code_dim = image_size, tokens, code_dim
        self.codebook_size, self.beta, self.channels = codebook_size, beta, tuple(channels)
        self.latent_dim = tokens * code_dim
        self.grid = image_size // 16
        flat = channels[-1] * self.grid**2
        self.enc = _conv_stack(self.channels)
        self.pre = nn.Linear(flat, self.latent_dim)
        self.codebook = nn.Embedding(codebook_size, code_dim)
        self.codebook.weight.data.uniform_(-1 / codebook_size, 1 / codebook_size)
        self.fc_dec = nn.Linear(self.latent_dim, flat)
        self.dec = _deconv_stack(self.channels)

    def _pre(self, x: torch.Tensor) -> torch.Tensor:
        return self.pre(self.enc(x).flatten(1)).view(-1, self.tokens, self.code_dim)

    def quantize(self, ze: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest codebook entries of (B, tokens, code_dim) vectors: (codes, vectors)."""
        d = (ze.unsqueeze(-2) - self.codebook.weight).pow(2).sum(-1)
        codes = d.argmin(-1)
        return codes, self.codebook(codes)

    def codes(self, x: torch.Tensor) -> torch.Tensor:
        """Discrete codes (B, tokens) of images."""
        return self.quantize(self._pre(x))[0]

    def embed(self, codes: torch.Tensor) -> torch.Tensor:
        """Flat latents (..., latent_dim) of codes (..., tokens)."""
        return self.codebook(codes).flatten(-2)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.embed(self.codes(x))

    def encode_with_codes(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Latents of images and their discrete codes (what the VQ-Transformer forecasts)."""
        codes = self.codes(x)
        return self.embed(codes), codes

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        h = self.fc_dec(z).view(-1, self.channels[-1], self.grid, self.grid)
        return self.dec(h)

    def loss(self, x: torch.Tensor, state: torch.Tensor | None = None
             ) -> dict[str, torch.Tensor]:
        inputs = _augmented(self, x)
        ze = self._pre(inputs)
        _, zq = self.quantize(ze)
        codebook = F.mse_loss(zq, ze.detach())
        commit = F.mse_loss(ze, zq.detach())
        zq_st = ze + (zq - ze).detach()  # straight-through estimator
        recon = self.decode(zq_st.flatten(1))
        rec = F.mse_loss(recon, x, reduction="sum") / len(x)
        out = {"loss": rec + codebook + self.beta * commit, "recon": rec, "commit": commit}
        _add_state_loss(self, out, ze.flatten(1), state)
        if inputs is not x:
            clean = _clean_target(self, self._pre, x)
            out["consistency"] = (ze - clean).pow(2).sum((1, 2)).mean()
            out["loss"] = out["loss"] + out["consistency"]
        return out


@contextmanager
def batch_statistics(module: nn.Module, momentum: float | None = 0.0) -> Iterator[None]:
    """Within the block every batch norm of ``module`` standardises by the batch's own
    statistics and moves its running ones at ``momentum`` (0: leaves them as they are;
    None: a cumulative average); after it each layer has its mode and momentum back."""
    layers = [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    saved = [(m.training, m.momentum) for m in layers]
    for m in layers:
        m.train()
        m.momentum = momentum
    try:
        yield
    finally:
        for m, (mode, momentum) in zip(layers, saved, strict=True):
            m.train(mode)
            m.momentum = momentum
