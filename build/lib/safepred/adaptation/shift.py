"""A per-frame shift signal: how far a frame's latent lies from the latents the monitor was
fitted on (Mahalanobis distance to the cal frames' latent mean and covariance), with a
threshold set on cal (its ``quantile``: the false-alarm rate on in-distribution frames)."""

from __future__ import annotations

import numpy as np


class LatentShift:
    """Mahalanobis distance of latents to a fitted Gaussian; ``shifted`` past the threshold."""

    def __init__(self, quantile: float = 0.99, ridge: float = 1e-3) -> None:
        self.quantile, self.ridge = quantile, ridge
        self.mean = np.zeros(0)
        self.precision = np.zeros((0, 0))
        self.threshold = float("inf")

    @property
    def fitted(self) -> bool:
        return self.mean.size > 0

    def fit(self, latents: np.ndarray) -> LatentShift:
        """Fit on the latents (n, D) of held-out in-distribution frames (cal)."""
        z = np.asarray(latents, float)
        if z.ndim != 2 or len(z) < z.shape[1] + 2:
            raise ValueError(f"need more latents than dimensions to fit a shift score, got "
                             f"{z.shape}")
        self.mean = z.mean(0)
        cov = np.cov(z, rowvar=False) + self.ridge * np.eye(z.shape[1])
        self.precision = np.linalg.inv(cov)
        self.threshold = float(np.quantile(self.score(z), self.quantile))
        return self

    def score(self, latents: np.ndarray) -> np.ndarray:
        """Distance of each latent (n, D) (or one, D) from the fitted frames."""
        d = np.atleast_2d(np.asarray(latents, float)) - self.mean
        return np.sqrt(np.einsum("nd,de,ne->n", d, self.precision, d))

    def state(self) -> dict:
        return {"mean": self.mean, "precision": self.precision,
                "threshold": float(self.threshold), "quantile": float(self.quantile)}

    @classmethod
    def from_state(cls, state: dict) -> LatentShift:
        out = cls(float(state["quantile"]))
        out.mean = np.asarray(state["mean"], float)
        out.precision = np.asarray(state["precision"], float)
        out.threshold = float(state["threshold"])
        return out
