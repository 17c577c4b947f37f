"""Running a collection: episodes driven in worker processes into the episode store (or
recorded as Tub v2 and decoded), resumed where a run stopped, and summarised."""

from __future__ import annotations

import ctypes
import dataclasses
import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np
import torch
from filelock import FileLock, Timeout
from tqdm.auto import tqdm

from safepred.collection.config import (
    EVAL_OFFSET,
    CollectConfig,
    episode_seed,
    randomized_episodes,
)
from safepred.collection.controllers import (
    assign_controllers,
    build_controller,
    prepare_controllers,
)
from safepred.controllers.base import Controller
from safepred.data.store import Episode, EpisodeStore
from safepred.data.tubs import TubLabelConfig, TubReader, decode_tubs
from safepred.errors import ConfigError, DataError
from safepred.systems import make_system, system_class, system_name
from safepred.systems.base import System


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
    """Drive the episodes ``args[1]`` on one torch thread, and give the process its threads
    back after: with ``num_envs: 1`` (or a Ray worker) this is the collecting process
    itself, and a fit that trains in it next must train as a fresh process would (torch's
    results depend on its thread count)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _drive(*args)
    finally:
        torch.set_num_threads(threads)


def _drive(cfg: CollectConfig, indices: list[int]) -> list[tuple[int, int]]:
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
    try:  # Linux: the kernel signals us when the parent dies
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

    if cfg.executor == "ray":
        _run_ray(cfg, todo, tick)
    elif n == 1:
        for chunk in chunks:
            tick(_worker(chunk))
    else:
        # a worker that dies raises BrokenProcessPool here instead of hanging the run
        with ProcessPoolExecutor(n, mp_context=mp.get_context("spawn"),
                                 initializer=_die_with_parent, initargs=(os.getpid(),)) as pool:
            for future in as_completed([pool.submit(_worker, c) for c in chunks]):
                tick(future.result())
    bar.close()


def _run_ray(cfg: CollectConfig, todo: list[int],
             tick: Callable[[list[tuple[int, int]]], None]) -> None:
    """One Ray task per episode, each writing its episode into the store under the root
    (resolved here, so every node writes where this process reads); an episode whose
    worker died twice, or that raised, stops the collection with what it wrote kept (a
    rerun collects only what is missing)."""
    from safepred.cluster import tasks

    cfg = dataclasses.replace(cfg, root=str(Path(cfg.root).resolve()))
    failed = []
    for i, done, error in tasks(_worker, [((cfg, [j]),) for j in todo], cfg.ray_address):
        if error is None:
            tick(done)
        else:
            failed.append((todo[i], error))
    if failed:
        index, error = failed[0]
        raise DataError(f"{len(failed)} of {len(todo)} episodes failed on the Ray cluster "
                        f"(episode {index}: {error}); the others are in {cfg.root}: run the "
                        "collection again to collect what is missing")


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

