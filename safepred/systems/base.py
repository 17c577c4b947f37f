"""The common shape of a robotic system: image observations, true state, safety, expert."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import cv2
import gymnasium as gym
import numpy as np


def resize_frame(frame: np.ndarray, size: int | tuple[int, int]) -> np.ndarray:
    """Resize an HxWx3 uint8 frame to ``size`` (square int or (width, height)), area-averaged."""
    wh = (size, size) if isinstance(size, int) else tuple(size)
    if frame.shape[1] == wh[0] and frame.shape[0] == wh[1]:
        return np.ascontiguousarray(frame)
    return cv2.resize(frame, wh, interpolation=cv2.INTER_AREA)


class System(gym.Env, ABC):
    """A gymnasium env whose observation is an image and whose info carries the truth.

    ``step`` and ``reset`` return uint8 frames of shape (image_size, image_size, 3) and an
    ``info`` dict with ``state`` (float32 vector, the true state) and ``safe`` (phi(state)).
    ``expert_action`` is privileged: it reads the true state and may only teach controllers.
    """

    name: str = ""
    state_names: tuple[str, ...] = ()
    action_dim: int = 1
    discrete_actions: int = 0  # > 0: actions are integers in [0, discrete_actions)
    #: Frames before the controller takes over (e.g. CarRacing's zoom-in animation).
    warmup_steps: int = 0
    #: Whether ``terminated`` always means the property was violated (an absorbing
    #: failure); where it does not, an end counts as a failure only if its state is unsafe.
    termination_implies_failure: bool = True
    #: Whether a collection records its episodes as donkeycar Tub v2 folders (``write_tub``,
    #: then decoded into the store) and whether recorded tubs (``collect.tubs``) are this
    #: system's; False: episodes go to the store directly
    records_tubs: bool = False
    #: Whether a recorded drive can be drawn again from its states in the system's own
    #: look (``redrawn_camera``; ``collect.randomized_look: own``, ``replay --look own``)
    redraws: bool = False
    #: Whether it takes ``randomize_appearance=True`` (a fresh look per episode:
    #: ``collect.randomized``, ``replay --shift``, ``uda``)
    randomizes: bool = False
    #: Whether the camera looks ahead over the ground to a horizon (a car's): the mount
    #: check then lets the ground slide under a car off its line (``adaptation.mount``)
    ground_camera: bool = False
    #: The camera picture's width over its height against the frame's: a 4:3 camera read
    #: as a square frame is 4/3. The mount check rolls in the camera's own pixels
    #: (``adaptation.mount``); a system that learns it from its first frame sets it then
    camera_aspect: float = 1.0

    def end_kind(self, terminated: bool, truncated: bool, info: dict[str, Any]) -> str:
        """How an episode ended (see ``safepred.data.windows.ENDS``)."""
        if terminated:
            failed = self.termination_implies_failure or not info.get("safe", True)
            return "failure" if failed else "terminated"
        return "time_limit"

    def __init__(self, image_size: int = 64) -> None:
        self.image_size = image_size
        self.observation_space = gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)

    @abstractmethod
    def state(self) -> np.ndarray:
        """The true low-dimensional state as float32."""

    @abstractmethod
    def is_safe(self, state: np.ndarray) -> bool:
        """The safety predicate phi(state)."""

    @abstractmethod
    def expert_action(self) -> np.ndarray:
        """A privileged action computed from the true state."""

    @property
    def fps(self) -> float | None:
        """Steps per second of the simulated robot (None: not known), which turns the
        episode-level metrics' steps into seconds."""
        return self.metadata.get("render_fps")

    @property
    def own_observation_space(self) -> gym.Space:
        """The space of ``observation()`` (the true state's, unless a system says else)."""
        n = len(self.state_names) or len(self.state())
        return gym.spaces.Box(-np.inf, np.inf, (n,), np.float32)

    def observation(self) -> Any:
        """The simulator's own observation, for a controller that reads it instead of the
        frames (an SB3 policy trained on it): the true state unless a system says else."""
        return self.state()

    def info(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """The info dict: true state and its safety."""
        s = self.state()
        out = {"state": s, "safe": bool(self.is_safe(s))}
        if extra:
            out.update(extra)
        return out

    def appearance_views(self, frames: np.ndarray, states: np.ndarray,
                         state_names: list[str], appearance: int,
                         steps: np.ndarray) -> np.ndarray:
        """The frames of one recorded episode at ``steps``, as the camera would have seen
        them under ``appearance`` (an appearance seed, not 0): what the invariance stage
        trains on (``data.views``). ``frames`` (T, S, S, 3) and ``states`` (T, D) are the
        whole episode, ``state_names`` the store's names of the state's columns.

        Raises:
            NotImplementedError: the system cannot draw a recorded moment anew.
        """
        raise NotImplementedError(f"{type(self).__name__} cannot re-render recorded frames "
                                  "under another appearance")

    def write_tub(self, path, camera: list[np.ndarray], actions: np.ndarray,
                  states: np.ndarray, meta: dict[str, Any]) -> None:
        """Record one episode (its camera frames, actions and true states) as a Tub v2
        at ``path`` with the tub metadata ``meta`` (systems that ``records_tubs``)."""
        raise NotImplementedError(f"{type(self).__name__} does not record tubs")

    @classmethod
    def tub_label(cls, system_kwargs: dict[str, Any]) -> tuple[str, float | None]:
        """The record key and threshold that say whether a recorded tub's step was safe
        (systems that ``records_tubs``): safe iff |record[key]| <= threshold."""
        raise NotImplementedError(f"{cls.__name__} does not record tubs")

    def redrawn_camera(self, states: np.ndarray, state_names: list[str], appearance: int,
                       steps: np.ndarray):
        """The camera frames of a recorded drive at ``steps``, drawn again from its
        ``states`` under ``appearance`` (systems that ``redraw``)."""
        raise NotImplementedError(f"{type(self).__name__} cannot draw a drive again")

    def action_vector(self, action: Any) -> np.ndarray:
        """Actions as stored: a float32 vector of length ``action_dim``."""
        return np.asarray(action, dtype=np.float32).reshape(self.action_dim)
