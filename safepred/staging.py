"""Train a predictor's declared stages in order, reusing a stage already trained.

The stages come from the task of the predictor's family (``tasks.stages``): each says what
it trains, what its samples read and which earlier stages they depend on. A stage's
checkpoint is keyed by what decides its weights (data, module, hyperparameters, trainer
limits, the keys of the stages it reads from, and the source of the code that trains it),
so a changed evaluator setting reuses the encoder already trained, and a stage trained by
other code is not.
After the stage that trains the encoder, every frame's latent is cached once, for the
stages that read latents and for scoring.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint
from torch.utils.data import DataLoader

from safepred.atomic import atomic_path, remove_stale
from safepred.data.datamodule import SequenceDataModule, uint8_to_chw
from safepred.data.latents import cache_latents
from safepred.data.views import (
    AppearanceBatches,
    Render,
    ViewDataset,
    render_views,
    view_episodes,
)
from safepred.errors import ConfigError
from safepred.keys import digest, source_digest
from safepred.models.encoders import batch_statistics
from safepred.tasks.base import SafetyTask
from safepred.tasks.stages import Stage

#: the code that decides a stage's weights (its source is part of every stage's key: a
#: stage trained by other code, say before a fix to how frames are read, is retrained, not
#: reused as if it were this code's)
TRAINING_CODE = ("safepred.staging", "safepred.models", "safepred.tasks", "safepred.data")

#: every stage name a family declares (``tasks.stages``)
STAGE_NAMES = ("encoder", "invariance", "forecaster", "evaluator", "predictor")

#: builds a trainer: (callbacks, max_epochs or None) -> Trainer
TrainerFactory = Callable[[list[L.Callback], "int | None"], L.Trainer]


@dataclass
class EarlyStoppingConfig:
    """Early stopping on the stop split's loss (``--early_stopping.*``)."""

    patience: int = 15
    min_delta: float = 1e-4

    def __post_init__(self) -> None:
        if self.patience < 1 or self.min_delta < 0:
            raise ConfigError("early_stopping.patience must be >= 1 and min_delta >= 0")


def stage_loaders(dm: SequenceDataModule, stage: Stage, latent_dir: Path | None,
                  out_steps: int, views_dir: Path | None = None):
    """The train and stop loaders of ``stage``: images or cached latents, windows,
    labelled steps or appearance views. Early stopping reads the stop split: val is kept
    for the bounds."""
    latents = latent_dir if stage.reads == "latents" else None
    if (stage.reads == "latents" or stage.samples == "views") and latent_dir is None:
        raise ValueError(f"stage {stage.name!r} reads latents, but no earlier stage trains "
                         "an encoder")
    if stage.samples == "views":
        names = view_episodes(dm)
        loaders = []
        for split in ("train", "stop"):
            ds = ViewDataset(dm.root, names[split], views_dir, latent_dir)
            batches = AppearanceBatches(ds.appearances, dm.batch_size, split == "train",
                                        dm.seed)
            loaders.append(DataLoader(ds, batch_sampler=batches, num_workers=dm.num_workers,
                                      persistent_workers=dm.num_workers > 0))
        return tuple(loaders)
    if stage.samples == "steps":
        ds = dm.evaluator_datasets(out_steps if latents else 1, latents)
        return dm.loader(ds["train"], True), dm.loader(ds["stop"], False)
    dm.use_latents(latents, out_steps)
    return dm.train_dataloader(), dm.stop_dataloader()


def encode_fn(encoder: torch.nn.Module):
    """uint8 frames (n, S, S, 3) -> (latents, codes or None) as numpy, for the cache."""
    encoder = encoder.eval()

    @torch.no_grad()
    def encode(images):
        device = next(encoder.parameters()).device
        z, codes = encoder.encode_with_codes(uint8_to_chw(images).to(device))
        return z.cpu().numpy(), None if codes is None else codes.cpu().numpy()

    return encode


@contextmanager
def _scratch(folder: Path) -> Iterator[Path]:
    """A folder that exists for the block and is removed after it."""
    folder.mkdir(parents=True, exist_ok=True)
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def fit_stage(task: SafetyTask, make_trainer: TrainerFactory, loaders, ckpt: Path,
              max_epochs: int | None, early: EarlyStoppingConfig) -> None:
    """Train the task's current stage with early stopping on the stop loader, keep its
    best weights and write them to ``ckpt`` (atomically)."""
    monitor = task.monitor()
    # checkpoints of the epochs go beside the stage files, in a folder named by this
    # process: a run killed mid-stage leaves it, and the next run removes it (its pid is gone)
    remove_stale(ckpt.parent, ".tmp-ckpt-")
    with _scratch(ckpt.parent / f".tmp-ckpt-{ckpt.stem}-{os.getpid()}") as tmp:
        best = ModelCheckpoint(dirpath=tmp, filename="best", monitor=monitor, mode="min",
                               save_top_k=1, enable_version_counter=False)
        stop = EarlyStopping(monitor=monitor, patience=early.patience,
                             min_delta=early.min_delta, mode="min")
        trainer = make_trainer([best, stop], max_epochs)
        trainer.fit(task, train_dataloaders=loaders[0], val_dataloaders=loaders[1])
        if best.best_model_path:
            state = torch.load(best.best_model_path, weights_only=False, map_location="cpu")
            task.load_state_dict(state["state_dict"])
        # under DDP every rank reads rank 0's checkpoint, in rank 0's temporary folder:
        # no rank may leave (and delete it) before all have read it (one process: no-op)
        trainer.strategy.barrier("fit_stage: best weights read")
        if trainer.is_global_zero:
            with atomic_path(ckpt) as part:
                torch.save(task.stage_module(task.stage).state_dict(), part)


def check_stage_epochs(epochs: dict[str, int] | None) -> None:
    """Reject ``stage_max_epochs`` names no predictor has (a typo). A system config's
    settings serve every variant, so a stage another predictor has is fine (the CNN has no
    encoder).

    Raises:
        ConfigError: naming the unknown stages and the known ones.
    """
    unknown = set(epochs or {}) - set(STAGE_NAMES)
    if unknown:
        raise ConfigError(f"stage_max_epochs names {sorted(unknown)}, which no predictor "
                          f"has; stages are {list(STAGE_NAMES)}")


def _load_stage(task: SafetyTask, stage: str, ckpt: Path) -> bool:
    """Load a trained stage's weights; a damaged file (truncated, not a state dict of this
    module) is named in one line and removed, so the stage is trained again."""
    try:
        task.stage_module(stage).load_state_dict(torch.load(ckpt, weights_only=True))
        return True
    except Exception as exc:  # torch raises several types for a damaged archive
        reason = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        print(f"[safepred] stage {stage}: {ckpt} is damaged ({reason}); training it again",
              flush=True)
        ckpt.unlink(missing_ok=True)
        return False


@torch.no_grad()
def clean_statistics(encoder: torch.nn.Module, store, names: list[str], batch: int = 64
                     ) -> None:
    """Estimate the encoder's batch-norm running statistics anew from the recorded frames
    of episodes ``names`` (a plain average over batches): after the invariance stage its
    weights have moved, and the statistics it kept were those of its old weights. What
    ``predict`` scores with and ``monitor.adapt`` starts from."""
    for m in encoder.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.reset_running_stats()
    with batch_statistics(encoder, momentum=None):
        for n in names:
            images = store.load(n).images
            for i in range(0, len(images), batch):
                if min(batch, len(images) - i) > 1:  # one frame has no batch statistics
                    encoder.encode(uint8_to_chw(images[i:i + batch]))


def appearance_views(task: SafetyTask, dm: SequenceDataModule, stage_dir: Path,
                     key: dict[str, Any], render: Render | None, render_key: Any) -> Path:
    """The invariance stage's appearance views, rendered once per store and setting (a
    second call finds them drawn)."""
    predictor = task.predictor
    if render is None:
        raise ConfigError(f"model.predictor.init_args.views is {predictor.views}, but this "
                          "store's frames cannot be drawn under other appearances (recordings "
                          "from a car, or a system without appearance_views): set it to 0")
    names = view_episodes(dm)
    spec = {"data": key.get("data"), "seed": key.get("seed"), "render": render_key,
            "views": predictor.views, "per_frame": predictor.views_per_frame,
            "episodes": names, "code": source_digest("safepred.data.views", "safepred.systems")}
    return render_views(dm.store, names["train"] + names["stop"], render, predictor.views,
                        predictor.views_per_frame, stage_dir / f"views-{digest(spec)}",
                        seed=int(key.get("seed") or 0))


def train_stages(task: SafetyTask, dm: SequenceDataModule, make_trainer: TrainerFactory,
                 stage_dir: Path, key: dict[str, Any], epochs: dict[str, int] | None = None,
                 early: EarlyStoppingConfig | None = None, render: Render | None = None,
                 render_key: Any = None) -> Path | None:
    """Train (or load) every stage of ``task`` in order; returns the latent cache (None when
    the predictor has no encoder). ``key`` holds what decides every stage (data, trainer
    limits, seed); ``epochs`` per-stage ``max_epochs``; ``render`` draws recorded frames
    under other appearances for the invariance stage (``System.appearance_views``), and
    ``render_key`` says what decides its drawings (the system and its settings)."""
    early, epochs = early or EarlyStoppingConfig(), epochs or {}
    check_stage_epochs(epochs)
    encoder = task.predictor.encoder
    if getattr(encoder, "state_weight", 0) > 0:
        dm.setup()
        if dm.state_scale is None:
            raise ConfigError(f"model.predictor.init_args.state_weight is "
                              f"{encoder.state_weight}, but the store {dm.root} records no "
                              "true states (recordings from a car have none): set it to 0")
    latent_dir, keys = None, {}
    for stage in task.stages:
        keys[stage.name] = k = digest({
            **key, "stage": stage.name, **task.stage_spec(stage.name),
            "inputs": {s: keys[s] for s in stage.after}, "epochs": epochs.get(stage.name),
            "code": source_digest(*TRAINING_CODE),
            # the defaults are what stages were always trained with: their keys stay valid
            **({"early_stopping": vars(early)} if early != EarlyStoppingConfig() else {})})
        ckpt = stage_dir / f"{stage.name}-{k}.pt"
        task.stage = stage
        views_dir = None
        if stage.samples == "views":
            views_dir = appearance_views(task, dm, stage_dir, key, render, render_key)
        loaders = stage_loaders(dm, stage, latent_dir, task.out_steps, views_dir)
        if ckpt.is_file() and _load_stage(task, stage.name, ckpt):
            print(f"[safepred] stage {stage.name}: reusing {ckpt}")
        else:
            print(f"[safepred] stage {stage.name}: training ({ckpt.name})", flush=True)
            fit_stage(task, make_trainer, loaders, ckpt, epochs.get(stage.name), early)
        if stage.samples == "views":
            clean_statistics(task.predictor.encoder, dm.store, view_episodes(dm)["train"])
        if stage.module == "encoder":
            latent_dir = cache_latents(dm.store, encode_fn(task.predictor.encoder),
                                       stage_dir / f"latents-{k}")
    dm.use_latents(None)
    return latent_dir
