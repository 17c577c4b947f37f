"""A small CNN policy on the last few frames, and the controller that runs it."""

from __future__ import annotations

from collections import deque

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from safepred.atomic import atomic_path
from safepred.controllers.base import Controller


def frames_to_tensor(frames: np.ndarray, size: int) -> torch.Tensor:
    """(B, F, H, W, 3) uint8 -> (B, 3F, size, size) float in [0, 1]."""
    x = torch.as_tensor(np.ascontiguousarray(frames))
    b, f, h, w, c = x.shape
    x = x.permute(0, 1, 4, 2, 3).reshape(b, f * c, h, w).float().div_(255.0)
    if h != size or w != size:
        x = F.interpolate(x, size=(size, size), mode="area")
    return x


class CNNPolicy(nn.Module):
    """Frames -> action. Discrete: logits over ``discrete_actions``; else actions in [low, high].

    Args:
        action_dim: length of the action vector.
        frames: how many recent frames are stacked (2 or more lets it see motion).
        size: input side; frames are area-resized to it.
        discrete_actions: > 0 for a discrete action space.
        low, high: bounds of continuous actions.
    """

    def __init__(self, action_dim: int, frames: int = 1, size: int = 32,
                 discrete_actions: int = 0, low=None, high=None) -> None:
        super().__init__()
        self.action_dim, self.frames, self.size = action_dim, frames, size
        self.discrete_actions = discrete_actions
        low = torch.full((action_dim,), -1.0) if low is None else torch.as_tensor(low).float()
        high = torch.full((action_dim,), 1.0) if high is None else torch.as_tensor(high).float()
        self.register_buffer("low", low.reshape(action_dim))
        self.register_buffer("high", high.reshape(action_dim))
        out = discrete_actions if discrete_actions else action_dim
        self.net = nn.Sequential(
            nn.Conv2d(3 * frames, 16, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Flatten(),
            nn.Linear(32 * (size // 8) ** 2, 128), nn.ReLU(),
            nn.Linear(128, out),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Raw outputs: logits (discrete) or actions scaled into [low, high]."""
        y = self.net(x)
        if self.discrete_actions:
            return y
        return self.low + (torch.tanh(y) + 1) * 0.5 * (self.high - self.low)

    def hparams(self) -> dict:
        return {"action_dim": self.action_dim, "frames": self.frames, "size": self.size,
                "discrete_actions": self.discrete_actions, "low": self.low.tolist(),
                "high": self.high.tolist()}


class ImagePolicyController(Controller):
    """Runs a ``CNNPolicy`` online, keeping its own short history of frames."""

    def __init__(self, policy: CNNPolicy, name: str = "distilled") -> None:
        self.policy = policy.eval()
        self.name = name
        self.history: deque[np.ndarray] = deque(maxlen=policy.frames)

    def reset(self, seed: int | None = None) -> None:
        self.history.clear()

    def stack(self, frame: np.ndarray) -> np.ndarray:
        """Push a frame; return the (F, H, W, 3) stack, padded with the first frame."""
        self.history.append(frame)
        while len(self.history) < self.policy.frames:
            self.history.appendleft(self.history[0])
        return np.stack(self.history)

    @torch.no_grad()
    def act(self, frame: np.ndarray) -> np.ndarray:
        x = frames_to_tensor(self.stack(frame)[None], self.policy.size)
        y = self.policy(x)[0]
        if self.policy.discrete_actions:
            return np.array([float(y.argmax())], np.float32)
        return y.numpy().astype(np.float32)

    def save(self, path) -> None:
        """Write the policy's hparams and weights to ``path`` (atomically)."""
        with atomic_path(path) as tmp:
            torch.save({"hparams": self.policy.hparams(),
                        "state_dict": self.policy.state_dict()}, tmp)

    @classmethod
    def load(cls, path, name: str = "distilled") -> ImagePolicyController:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        policy = CNNPolicy(**ckpt["hparams"])
        policy.load_state_dict(ckpt["state_dict"])
        return cls(policy, name)
