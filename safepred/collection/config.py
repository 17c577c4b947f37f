"""What a collection gathers: the ``collect`` section (``CollectConfig``), its controllers'
settings (``ControllerConfig``, ``DistillConfig``) and the seeds and indices of its episodes."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from safepred.cluster import check_executor
from safepred.data.tubs import TubLabelConfig
from safepred.errors import ConfigError
from safepred.imports import dotted
from safepred.systems import canonical, frame_rate, system_class


@dataclass
class ControllerConfig:
    """One controller of the mix, with its perturbations.

    ``kind``: ``distilled`` (a CNN taught by the expert, the default), ``sb3`` (a saved
    stable-baselines3 policy at ``path``, of algorithm ``algo``, reading the ``frames`` or
    the env's own observations, ``observation: env``), ``random``, or the dotted path of a
    controller of your own: a ``safepred.controllers.base.Controller`` subclass (built with
    ``options``, and ``system`` and ``seed`` where its constructor takes them) or a
    function ``frame -> action``. ``weight``: share of episodes. The perturbations apply
    to every kind.
    """

    kind: str = "distilled"
    weight: float = 1.0
    noise: float = 0.0
    epsilon: float = 0.0
    steer_bias: float = 0.0
    action_bias: list[float] | None = None
    noise_corr: float = 0.9
    path: str | None = None
    algo: str = "dqn"
    frames: int = 2
    #: what an sb3 policy reads: ``frames`` (the camera) or ``env`` (the env's observations)
    observation: str = "frames"
    #: a controller class's keyword arguments (``kind``: a dotted path)
    options: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        if self.observation != "frames" and self.kind != "sb3":
            raise ConfigError(f"controller observation={self.observation!r} is for kind sb3; "
                              f"a {self.kind} controller reads the frames")
        if self.kind in BUILTIN_CONTROLLERS:
            if self.options is not None:
                raise ConfigError(f"controller options are for a controller of your own; "
                                  f"kind {self.kind} takes its settings as keys of its own")
            return
        if "." not in self.kind:
            raise ConfigError(f"controller kind {self.kind!r} is neither one of "
                              f"{list(BUILTIN_CONTROLLERS)} nor the dotted path of a controller "
                              "class or function of your own")
        obj = dotted(self.kind, "controller")  # before any episode is collected
        if not callable(obj):
            raise ConfigError(f"controller {self.kind!r} is neither a safepred Controller "
                              "subclass nor a function frame -> action")


#: the controller kinds safepred has
BUILTIN_CONTROLLERS = ("distilled", "sb3", "random")


@dataclass
class DistillConfig:
    """DAgger settings for the ``distilled`` controllers (see ``controllers.distill``)."""

    iterations: int = 3
    episodes_per_iteration: int = 4
    max_steps: int = 400
    epochs: int = 4
    frames: int = 1
    policy_size: int = 32
    beta: float = 0.5
    expert_noise: float = 0.1
    seed: int = 12345


#: what a randomized Donkey drive records, and what ``replay --look`` shows the monitor:
#: the frames the camera saw, or the drive drawn again in the system's own look
LOOKS = ("camera", "own")


@dataclass
class CollectConfig:
    """What to collect and where."""

    #: a built-in system's name (``donkey``, ``cartpole``, ``carracing``) or the class path
    #: of a ``System`` subclass of your own
    system: str
    root: str
    episodes: int = 20
    max_steps: int = 500
    #: extra episodes that only cal / val / test use (calibration and bounds rest on the
    #: number of independent episodes; these cost simulation and inference, not training)
    eval_episodes: int = 0
    #: their length (None: ``max_steps``)
    eval_max_steps: int | None = None
    image_size: int = 64
    num_envs: int = 1
    seed: int = 0
    system_kwargs: dict[str, Any] = field(default_factory=dict)
    controllers: list[ControllerConfig] = field(default_factory=lambda: [ControllerConfig()])
    distill: DistillConfig = field(default_factory=DistillConfig)
    #: share of the training episodes driven under the system's randomized appearance
    #: (domain randomization: a fresh palette, light and texture per episode, drawn from the
    #: episode's seed). Evaluation episodes (cal / val / test) keep the system's own look,
    #: so the calibration and the bounds are those of the camera the robot has.
    randomized: float = 0.0
    #: what a randomized episode records: ``camera``, the frames its camera saw, or
    #: ``own``, the same drive drawn again from its recorded poses in the system's own
    #: look (donkey). With ``own`` the monitor learns how the controller drives under new
    #: palettes from frames of the look it is trained on, and its encoder spends nothing
    #: on the palettes; the invariance stage (``predictor.views``) then carries a new
    #: palette to that look
    randomized_look: str = "camera"
    tubs: list[str] = field(default_factory=list)
    label: TubLabelConfig = field(default_factory=TubLabelConfig)
    progress: bool = True
    #: where the episodes are driven: ``local`` (``num_envs`` worker processes here) or
    #: ``ray`` (one Ray task per episode, on the cluster at ``ray_address``; the root must
    #: then be a path every node reaches). Either holds the same episodes, to the byte
    executor: str = "local"
    #: the Ray cluster (``auto``, ``ray://host:10001``; None: Ray on this machine alone)
    ray_address: str | None = None

    def __post_init__(self) -> None:
        check_executor(self.executor, "collect.executor")
        self.system = canonical(self.system)
        cls = system_class(self.system)
        if self.randomized and not cls.randomizes:
            raise ConfigError(f"collect.randomized needs a system with a randomized appearance "
                              f"(randomize_appearance); {self.system} has none: set it to 0")
        if self.episodes < 1 or self.max_steps < 1 or self.num_envs < 1:
            raise ConfigError("collect.episodes, max_steps and num_envs must be >= 1")
        if self.image_size < 16 or self.image_size % 16:
            raise ConfigError(f"collect.image_size must be a multiple of 16 (the encoders halve "
                              f"it four times), got {self.image_size}; e.g. 64")
        if self.eval_episodes < 0 or (self.eval_max_steps is not None
                                      and self.eval_max_steps < 1):
            raise ConfigError("collect.eval_episodes must be >= 0 and eval_max_steps >= 1")
        if self.tubs and not cls.records_tubs:
            raise ConfigError(f"collect.tubs (recorded Tub v2 folders) is for a system that "
                              f"records tubs (donkey); {self.system} does not")
        if not self.controllers:
            raise ConfigError("collect.controllers must list at least one controller")
        if not 0.0 <= self.randomized <= 1.0:
            raise ConfigError(f"collect.randomized is the share of training episodes under a "
                              f"randomized appearance, between 0 and 1; got {self.randomized}")
        if self.randomized and self.tubs:
            raise ConfigError("collect.randomized is for simulated episodes; recorded tubs "
                              "(collect.tubs) have the look they were driven in: set it to 0")
        if self.randomized_look not in LOOKS:
            raise ConfigError(f"collect.randomized_look is camera (the frames the camera saw) "
                              f"or own (the drive drawn again in the system's own look); got "
                              f"{self.randomized_look!r}")
        if self.randomized_look == "own" and (not cls.redraws or not self.randomized):
            raise ConfigError("collect.randomized_look own draws randomized drives again from "
                              "their recorded poses: it needs a system that can (donkey) and "
                              "collect.randomized > 0")
        check_root(self.root, "collect.root")

    def frame_rate(self) -> float | None:
        """The collecting system's steps per second (None for recorded drives: not known)."""
        return None if self.tubs else frame_rate(self.system, self.image_size,
                                                 self.system_kwargs)

    def provenance(self) -> dict[str, Any]:
        """The settings that determine the data (not how fast it is collected)."""
        d = dataclasses.asdict(self)
        for k in ("num_envs", "episodes", "eval_episodes", "progress", "root", "executor",
                  "ray_address"):
            d.pop(k)
        for c in d["controllers"]:  # stores collected before these options keep theirs
            if c.get("options") is None:
                c.pop("options", None)
            if c.get("observation") == "frames":
                c.pop("observation", None)
        if not self.randomized:  # stores collected before the option keep their provenance
            d.pop("randomized")
        if self.randomized_look == "camera":
            d.pop("randomized_look")
        d["episode_seeds"] = "SeedSequence([seed, index])"
        return d

    def plain(self, **changes: Any) -> CollectConfig:
        """This config for plain episodes (``episodes`` of them, no evaluation episodes) with
        ``changes``: fresh drives of the same system and policy for an audit, a benchmark
        or a replay. Nothing of the evaluation episodes stays, their length included, so
        what these collect does not depend on it."""
        return dataclasses.replace(self, **{"eval_episodes": 0, "eval_max_steps": None,
                                            **changes})

    @property
    def eval_steps(self) -> int:
        """How long the episodes that cal, val and test hold run: the evaluation episodes'
        length where there are evaluation episodes, else the training episodes'."""
        return (self.eval_max_steps if self.eval_episodes else None) or self.max_steps

    def indices(self) -> list[int]:
        """Episode indices: training episodes 0.., evaluation episodes from ``EVAL_OFFSET``."""
        return list(range(self.episodes)) + [EVAL_OFFSET + j for j in range(self.eval_episodes)]


def randomized_episodes(cfg: CollectConfig) -> set[int]:
    """The training episodes driven under a randomized appearance: ``round(randomized *
    episodes)`` of them, drawn without replacement by a stream of their own, so the choice
    does not follow the controllers' interleaved order."""
    n = round(cfg.randomized * cfg.episodes)
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0x5A77]))
    return {int(i) for i in rng.choice(cfg.episodes, size=n, replace=False)}


def episode_seed(seed: int, index: int) -> int:
    """The simulator / controller seed of episode ``index``: an independent stream per
    (collection seed, episode), spawned by ``numpy.random.SeedSequence``."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


#: folders a data root must never be, nor lie in: writing episodes there would scatter
#: files among the system's own
SYSTEM_FOLDERS = ("/", "/bin", "/boot", "/dev", "/etc", "/lib", "/lib32", "/lib64", "/proc",
                  "/sbin", "/sys", "/usr")


def check_root(root: str | Path, key: str) -> None:
    """Refuse a data root that is ``/`` or lies in a system folder."""
    path = Path(os.path.abspath(os.path.expanduser(str(root))))
    for folder in SYSTEM_FOLDERS:
        f = Path(folder)
        if path == f or (folder != "/" and f in path.parents):
            raise ConfigError(f"{key} {str(root)!r} is {'' if path == f else 'inside '}the "
                              f"system folder {folder}; give a folder of your own, e.g. "
                              "data/donkey")


#: index of the first evaluation episode (so adding training episodes never renames them)
EVAL_OFFSET = 1_000_000

