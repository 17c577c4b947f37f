"""Collecting safety-labelled image episodes: the ``collect`` section, its controllers and
the runs that write the episode store (``python -m safepred.collect`` is the command)."""

from safepred.collection.config import (
    BUILTIN_CONTROLLERS,
    EVAL_OFFSET,
    LOOKS,
    CollectConfig,
    ControllerConfig,
    DistillConfig,
    check_root,
    episode_seed,
    randomized_episodes,
)
from safepred.collection.controllers import (
    assign_controllers,
    build_controller,
    controller_cache,
    prepare_controllers,
    share_controller,
)
from safepred.collection.episodes import collect, run_episode, store_path, summarize, tub_meta

__all__ = ["BUILTIN_CONTROLLERS", "EVAL_OFFSET", "LOOKS", "CollectConfig", "ControllerConfig",
           "DistillConfig", "assign_controllers", "build_controller", "check_root", "collect",
           "controller_cache", "episode_seed", "prepare_controllers", "randomized_episodes",
           "run_episode", "share_controller", "store_path", "summarize", "tub_meta"]
