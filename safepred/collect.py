"""Collect safety-labelled image episodes: ``python -m safepred.collect --config conf/X.yaml``.

Reads the ``collect`` section of the config (see ``CollectConfig``), trains or loads the
configured image controllers, runs episodes (in ``num_envs`` processes) and writes them
to the episode store. A system that ``records_tubs`` (Donkey) records its episodes as Tub
v2 first, and they are then decoded into the store. Reruns resume: finished episodes are
kept, missing ones are collected.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from filelock import FileLock, Timeout
from tqdm.auto import tqdm

from safepred.controllers.base import Controller, NoisyController, RandomController
from safepred.data.store import Episode, EpisodeStore
from safepred.data.tubs import TubLabelConfig, TubReader, decode_tubs
from safepred.errors import ConfigError, run_main
from safepred.keys import digest
from safepred.systems import canonical, frame_rate, make_system, system_class, system_name
from safepred.systems.base import System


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
        from safepred.imports import dotted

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

    def __post_init__(self) -> None:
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
        for k in ("num_envs", "episodes", "eval_episodes", "progress", "root"):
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


def parser():
    """``python -m safepred.collect``'s parser: the ``collect`` section (and the fit's other
    sections, read past, so ``conf/<system>.yaml`` serves both)."""
    from safepred.cli import accept_fit_keys, make_parser

    p = make_parser("python -m safepred.collect", __doc__)
    p.add_argument("--collect", type=CollectConfig, required=True,
                   help="what to collect and where (CollectConfig)")
    return accept_fit_keys(p)


def config_from_args(argv: list[str] | None) -> CollectConfig:
    """``--config a.yaml [--config b.yaml] [--collect.key=value ...]`` -> CollectConfig."""
    from safepred.cli import parse

    return parse(parser(), argv).collect


# ----------------------------------------------------------------------------- controllers


def controller_cache(cfg: CollectConfig) -> Path:
    """Where the distilled policy for this system and distillation config is kept."""
    key = digest({"system": cfg.system, "kwargs": cfg.system_kwargs,
                   "size": cfg.image_size, "distill": dataclasses.asdict(cfg.distill)})
    return Path(cfg.root) / "controllers" / f"distilled-{key}.pt"


def share_controller(source: CollectConfig, target: CollectConfig) -> None:
    """Give ``target`` the distilled policy of ``source`` (fresh or shifted episodes of the
    controller whose safety is predicted, not a policy distilled anew), unless it has one."""
    policy, copy = controller_cache(source), controller_cache(target)
    if policy.is_file() and not copy.is_file():
        import shutil

        from safepred.atomic import atomic_path

        with atomic_path(copy) as tmp:
            shutil.copyfile(policy, tmp)


def prepare_controllers(cfg: CollectConfig) -> None:
    """Train the distilled policy once (cached under ``root/controllers``)."""
    if not any(c.kind == "distilled" for c in cfg.controllers):
        return
    path = controller_cache(cfg)
    if path.is_file():
        return
    from safepred.controllers.distill import distill

    system = make_system(cfg.system, cfg.image_size, **cfg.system_kwargs)
    d = cfg.distill
    learner = distill(system, d.iterations, d.episodes_per_iteration, d.max_steps, d.epochs,
                      d.frames, d.policy_size, d.beta, d.expert_noise, seed=d.seed,
                      progress=cfg.progress)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{path.name}-{os.getpid()}")
    learner.save(tmp)
    tmp.replace(path)
    system.close()


def build_controller(spec: ControllerConfig, cfg: CollectConfig, system: System,
                     seed: int) -> Controller:
    """The controller of ``spec``, wrapped in its perturbations."""
    discrete = system.discrete_actions
    low = None if discrete else system.action_space.low
    high = None if discrete else system.action_space.high
    if spec.kind == "distilled":
        from safepred.controllers.cnn import ImagePolicyController

        base: Controller = ImagePolicyController.load(controller_cache(cfg))
    elif spec.kind == "sb3":
        from safepred.controllers.sb3 import SB3Controller

        if not spec.path:
            raise ConfigError("a controller of kind sb3 needs `path` to a saved SB3 zip")
        base = SB3Controller(spec.path, spec.algo, cfg.image_size, spec.frames,
                             observation=spec.observation, system=system)
    elif spec.kind == "random":
        base = RandomController(system.action_dim, discrete, low, high, seed)
    else:
        base = custom_controller(spec, system, seed)
    if spec.noise or spec.epsilon or spec.steer_bias or spec.action_bias:
        if spec.action_bias is not None and len(spec.action_bias) != system.action_dim:
            raise ConfigError(f"action_bias needs {system.action_dim} values for {cfg.system}")
        return NoisyController(base, spec.noise, spec.epsilon, spec.steer_bias, spec.noise_corr,
                               low=low, high=high, discrete_actions=discrete, seed=seed,
                               action_bias=spec.action_bias)
    return base


def custom_controller(spec: ControllerConfig, system: System, seed: int) -> Controller:
    """A controller of the user's, named by the dotted path ``spec.kind``."""
    import inspect

    from safepred.controllers.base import FunctionController
    from safepred.imports import dotted

    obj, name = dotted(spec.kind, "controller"), spec.kind.rpartition(".")[2]
    kwargs = dict(spec.options or {})
    if isinstance(obj, type) and issubclass(obj, Controller):
        params = inspect.signature(obj).parameters
        for key, value in (("system", system), ("seed", seed)):
            if key in params and key not in kwargs:
                kwargs[key] = value
        try:
            return obj(**kwargs)
        except TypeError as exc:
            raise ConfigError(f"controller {spec.kind}: {exc}") from None
    if callable(obj) and not isinstance(obj, type):
        if kwargs:
            raise ConfigError(f"controller {spec.kind} is a function: it takes no options")
        return FunctionController(obj, name)
    raise ConfigError(f"controller {spec.kind!r} is neither a safepred Controller subclass "
                      "nor a function frame -> action")


def assign_controllers(cfg: CollectConfig, n: int | None = None) -> list[int]:
    """Controller index of each of ``n`` (default ``cfg.episodes``) episodes: weighted,
    interleaved, deterministic."""
    w = np.array([c.weight for c in cfg.controllers], float)
    if (w < 0).any() or w.sum() <= 0:
        raise ConfigError("controller weights must be >= 0 and not all 0")
    counts = np.zeros(len(w))
    out = []
    for _ in range(cfg.episodes if n is None else n):
        i = int(np.argmin((counts + 1) / np.where(w > 0, w, np.inf)))
        counts[i] += 1
        out.append(i)
    return out


# ----------------------------------------------------------------------------- episodes


def run_episode(system: System, controller: Controller, seed: int, max_steps: int):
    """Drive one episode; returns frames, actions, states, safety flags, camera frames and
    how it ended (``failure``, ``terminated`` or ``time_limit``)."""
    frame, info = system.reset(seed=seed)
    controller.reset(seed)
    frames, actions, states, safe, camera = [], [], [], [], []
    end = "time_limit"
    for _ in range(max_steps):
        action = controller.act(frame)
        frames.append(frame)
        actions.append(system.action_vector(action))
        states.append(info["state"])
        safe.append(info["safe"])
        if hasattr(system, "last_camera_frame"):
            camera.append(system.last_camera_frame)
        frame, _, terminated, truncated, info = system.step(action)
        if terminated or truncated:
            end = system.end_kind(terminated, truncated, info)
            break
    return (np.stack(frames), np.stack(actions), np.stack(states),
            np.asarray(safe, np.uint8), camera, end)


def tub_meta(controller: str, seed: int, end: str = "time_limit", role: str = "train",
             randomized: bool = False, look: str = "camera") -> dict[str, Any]:
    """The metadata a recorded episode's tub carries."""
    meta: dict[str, Any] = {"controller": controller, "seed": seed, "end": end, "role": role}
    if randomized:
        meta["appearance"] = "randomized"
    if look != "camera":
        meta["look"] = look
    return meta


def _worker(args: tuple[CollectConfig, list[int]]) -> list[tuple[int, int]]:
    cfg, indices = args
    import torch

    torch.set_num_threads(1)
    system = make_system(cfg.system, cfg.image_size, **cfg.system_kwargs)
    randomized = randomized_episodes(cfg)
    shifted = make_system(cfg.system, cfg.image_size,
                          **dict(cfg.system_kwargs, randomize_appearance=True)) \
        if randomized & set(indices) else None
    plan = assign_controllers(cfg)
    eval_plan = assign_controllers(cfg, cfg.eval_episodes)
    store = None if system.records_tubs else EpisodeStore.open(store_path(cfg))
    done = []
    for i in indices:
        role = "eval" if i >= EVAL_OFFSET else "train"
        c = eval_plan[i - EVAL_OFFSET] if role == "eval" else plan[i]
        steps = cfg.eval_steps if role == "eval" else cfg.max_steps
        spec = cfg.controllers[c]
        seed = episode_seed(cfg.seed, i)
        env = shifted if i in randomized else system
        ctrl = build_controller(spec, cfg, env, seed)
        images, actions, states, safe, camera, end = run_episode(env, ctrl, seed, steps)
        look = cfg.randomized_look if i in randomized else "camera"
        if look == "own":  # the drive's camera frames, drawn again in the system's own look
            camera = list(system.redrawn_camera(states, list(system.state_names),
                                                system.appearance_seed, np.arange(len(states))))
        meta = {"controller": ctrl.name, "controller_index": c, "seed": seed,
                "system": cfg.system, "end": end, "role": role}
        if i in randomized:
            meta["appearance"] = "randomized"
        if store is not None:
            store.write_episode(i, Episode(images, actions, states, safe, meta))
        else:
            system.write_tub(Path(cfg.root) / "tubs" / f"ep_{i:06d}", camera, actions, states,
                             tub_meta(ctrl.name, seed, end, role, i in randomized, look))
        done.append((i, len(safe)))
    system.close()
    if shifted is not None:
        shifted.close()
    return done


def store_path(cfg: CollectConfig) -> Path:
    """The episode store of a collection that records no tubs."""
    return Path(cfg.root) / "episodes_store"


def collect(cfg: CollectConfig) -> EpisodeStore:
    """Collect (or resume) the configured episodes and return the store for training.

    Two runs on one data root take turns (a file lock): the second waits and then finds
    the episodes the first one wrote, so it collects only what is still missing.
    """
    root = Path(cfg.root)
    root.mkdir(parents=True, exist_ok=True)
    lock = FileLock(str(root / ".collect.lock"))
    try:
        lock.acquire(timeout=0)
    except Timeout:
        print(f"[safepred] another run is collecting into {root}; waiting for it", flush=True)
        lock.acquire()
    try:
        return _collect(cfg, root)
    finally:
        lock.release()


def _collect(cfg: CollectConfig, root: Path) -> EpisodeStore:
    cls = system_class(cfg.system)
    if cls.records_tubs and cfg.tubs:
        return decode_tubs(cfg.tubs, root, cfg.image_size, cfg.label, cfg.progress)
    system = make_system(cfg.system, cfg.image_size, **cfg.system_kwargs)
    manifest = {"system": cfg.system, "state_names": list(system.state_names),
                "action_dim": system.action_dim,
                "image_shape": [cfg.image_size, cfg.image_size, 3],
                "label_source": "true state (simulator)", "config": cfg.provenance()}
    name = system_name(cfg.system, cfg.system_kwargs)
    if name != cfg.system:  # what runs are named after (the built-ins' manifests unchanged)
        manifest["name"] = name
    system.close()
    tub_root = root / "tubs"
    if cls.records_tubs:
        tub_root.mkdir(parents=True, exist_ok=True)
        EpisodeStore.create(root / "tub_provenance", manifest)  # refuses a changed config
        todo = [i for i in cfg.indices() if not (tub_root / f"ep_{i:06d}").is_dir()]

        def meta_of(i: int) -> dict | None:
            tub = tub_root / f"ep_{i:06d}"
            return TubReader(tub).metadata if (tub / "manifest.json").is_file() else None
    else:
        store = EpisodeStore.create(store_path(cfg), manifest)
        todo = [i for i in cfg.indices() if not store.has(i)]

        def meta_of(i: int) -> dict | None:
            return store.load(i).meta if store.has(i) else None
    _check_randomized_share(cfg, meta_of)
    if todo:
        prepare_controllers(cfg)
        _run_parallel(cfg, todo)
    if cls.records_tubs:
        tubs = [str(tub_root / f"ep_{i:06d}") for i in cfg.indices()]
        key, threshold = cls.tub_label(cfg.system_kwargs)
        label = TubLabelConfig(key=key, threshold=threshold)
        return decode_tubs(tubs, root, cfg.image_size, label, cfg.progress)
    store = EpisodeStore.open(store_path(cfg))
    store.seal()  # complete now: what verify checks the store against
    return store


def _check_randomized_share(cfg: CollectConfig,
                            meta_of: Callable[[int], dict | None]) -> None:
    """Refuse to resume a root whose training episodes were randomized for another count.

    ``randomized_episodes`` draws the randomized share from ``collect.episodes``, which is
    not in the provenance (a root grows by collecting more episodes). Resumed with another
    count, the episodes already there would keep the old draw and the new ones follow the
    new: a share of neither. Every training episode on disk (``meta_of(i)``, None where
    episode ``i`` is not collected yet) must agree with this count's.
    """
    if not cfg.randomized:
        return
    chosen = randomized_episodes(cfg)
    wrong = [i for i in range(cfg.episodes) if (meta := meta_of(i)) is not None
             and (meta.get("appearance") == "randomized") != (i in chosen)]
    if wrong:
        raise ConfigError(
            f"collect.root {cfg.root} holds training episodes whose appearance disagrees with "
            f"collect.randomized {cfg.randomized} of collect.episodes {cfg.episodes} (episodes "
            f"{wrong[:5]}{' ...' if len(wrong) > 5 else ''}): the randomized share is drawn "
            "from the count, so this root was collected with another collect.episodes. Use "
            "that count, or collect into a new collect.root")


def _die_with_parent(parent: int) -> None:
    """Worker initializer: end this worker when the collecting process is gone (killed, even
    with -9), instead of writing on and then waiting forever for work."""
    import threading

    try:  # Linux: the kernel signals us when the parent dies
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch() -> None:  # everywhere else: poll
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    if os.getppid() != parent:
        os._exit(1)
    threading.Thread(target=watch, daemon=True).start()


def _run_parallel(cfg: CollectConfig, todo: list[int]) -> None:
    n = min(cfg.num_envs, len(todo))
    chunks = [(cfg, [i]) for i in todo]
    bar = tqdm(total=len(todo), desc=f"collect {cfg.system}", unit="ep", disable=not cfg.progress)
    frames, start = 0, time.perf_counter()

    def tick(done: list[tuple[int, int]]) -> None:
        nonlocal frames
        frames += sum(length for _, length in done)
        bar.update(len(done))
        bar.set_postfix(fps=f"{frames / (time.perf_counter() - start):.0f}")

    if n == 1:
        for chunk in chunks:
            tick(_worker(chunk))
    else:
        # a worker that dies raises BrokenProcessPool here instead of hanging the run
        with ProcessPoolExecutor(n, mp_context=mp.get_context("spawn"),
                                 initializer=_die_with_parent, initargs=(os.getpid(),)) as pool:
            for future in as_completed([pool.submit(_worker, c) for c in chunks]):
                tick(future.result())
    bar.close()


def summarize(store: EpisodeStore, horizons: list[int] | None = None) -> dict[str, Any]:
    """Quality of the collection: episode lengths, safe fraction, unsafe share per horizon."""
    eps = store.episodes()
    lengths = np.array([len(e) for e in eps])
    safe = np.concatenate([np.asarray(e.safe) for e in eps])
    out: dict[str, Any] = {"episodes": len(eps), "frames": int(lengths.sum()),
                           "mean_episode_length": float(lengths.mean()),
                           "fraction_safe": float(safe.mean())}
    for k in horizons or []:
        labels = np.concatenate([np.asarray(e.safe)[k:] for e in eps if len(e) > k] or [[]])
        out[f"unsafe_fraction@k{k}"] = float(1 - labels.mean()) if len(labels) else float("nan")
    per_ctrl: dict[str, list[float]] = {}
    for e in eps:
        per_ctrl.setdefault(e.meta.get("controller", "?"), []).append(float(np.mean(e.safe)))
    out["fraction_safe_by_controller"] = {k: float(np.mean(v)) for k, v in per_ctrl.items()}
    return out


def _collect_and_summarize(argv: list[str] | None) -> None:
    from safepred.cli import parse

    cfg = parse(parser(), argv)
    store = collect(cfg.collect)
    horizons = (cfg.data or {}).get("horizons") if isinstance(cfg.data, dict) else None
    print(json.dumps(summarize(store, horizons), indent=2))


def main(argv: list[str] | None = None) -> int:
    from safepred.console import quiet

    quiet()
    return run_main(_collect_and_summarize, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    raise SystemExit(main())
