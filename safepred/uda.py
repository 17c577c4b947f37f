"""Evaluators under distribution shift: Normal / OOD / Mix F1 and FPR (the paper's tables).

Normal: real test-split frames. OOD: frames the evaluator never saw the like of, with true
labels: the VAE's decodes of those test frames (the composite image pipeline's own shift)
and, for the simulated systems, frames of fresh episodes under shifted lighting and
texture (``randomize_appearance``: Donkey's track colours and light, CarRacing's domain
randomisation, CartPole's colour gains and inverted background). Mix: both. Evaluated:
the CNN image evaluator, a latent evaluator on the encoder's latents, and the image
evaluator with MEMO.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from safepred.adaptation.memo import MEMO
from safepred.calibration.metrics import f1_score, false_positive_rate
from safepred.data.datamodule import uint8_to_chw
from safepred.data.store import EpisodeStore
from safepred.errors import ConfigError
from safepred.models.evaluators import CNNEvaluator
from safepred.models.predictors import CompositeLatentPredictor
from safepred.tasks import CompositeLatentTask


@dataclass
class UDAConfig:
    """Settings of the shift evaluation (``--uda.enabled=true`` with a composite image model)."""

    enabled: bool = False
    samples: int = 300
    ood_episodes: int = 8
    views: int = 16
    lr: float = 5e-3
    steps: int = 1
    adapt: str = "all"
    seed: int = 0


def _frames(store: EpisodeStore, names: list[str], n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    eps = [store.load(name) for name in names]
    pool = [(e, t) for e, ep in enumerate(eps) for t in range(len(ep))]
    pick = rng.choice(len(pool), min(n, len(pool)), replace=False)
    imgs = np.stack([np.asarray(eps[pool[i][0]].images[pool[i][1]]) for i in pick])
    safe = np.array([int(eps[pool[i][0]].safe[pool[i][1]]) for i in pick])
    return imgs, safe


#: the stream of seeds of the shifted episodes (``SeedSequence([seed, SHIFT_STREAM])``), so
#: they are drawn apart from the collection's own episodes
SHIFT_STREAM = 1


def shifted_config(collect_cfg, episodes: int):
    """The collection settings of fresh episodes under randomized lighting and texture
    (every built-in system has ``randomize_appearance``), under ``<root>/ood-shifted``;
    None for recorded tubs."""
    if collect_cfg.tubs:
        return None
    kwargs = dict(collect_cfg.system_kwargs, randomize_appearance=True)
    seed = int(np.random.SeedSequence([collect_cfg.seed, SHIFT_STREAM]).generate_state(1)[0])
    return dataclasses.replace(collect_cfg, root=str(Path(collect_cfg.root) / "ood-shifted"),
                               episodes=episodes, eval_episodes=0, seed=seed,
                               system_kwargs=kwargs)


def shift_evaluation(task, dm, latent_dir, ood: EpisodeStore | None, cfg: UDAConfig,
                     fit_stage) -> dict[str, float]:
    """Normal / OOD / Mix F1 and FPR of the image, latent and MEMO image evaluators of a
    composite image model; ``fit_stage(task, loaders, ckpt)`` trains the latent evaluator
    it is compared with (on the same frozen encoder, on true latents of real frames)."""
    evaluator = getattr(task.predictor, "evaluator", None)
    if not isinstance(evaluator, CNNEvaluator) or latent_dir is None:
        raise ConfigError("uda needs a model with a VAE and a CNN image evaluator: use "
                          "--config safepred/variants/composite_image.yaml")
    lat = CompositeLatentTask(CompositeLatentPredictor(
        len(dm.horizons), dm.image_size, dm.action_dim,
        latent_dim=task.predictor.encoder.latent_dim), dm.horizons)
    lat.predictor.encoder.load_state_dict(task.predictor.encoder.state_dict())
    lat.stage = "evaluator"
    ds = dm.evaluator_datasets(1, latent_dir)
    ckpt = Path(latent_dir).parent / f"uda-latent-evaluator-{Path(latent_dir).name}.pt"
    if ckpt.is_file():
        lat.stage_module("evaluator").load_state_dict(torch.load(ckpt, weights_only=True))
    else:
        fit_stage(lat, (dm.loader(ds["train"], True), dm.loader(ds["stop"], False)), ckpt)
    test_names = [dm.names[i] for i in dm.episode_splits["test"]]
    return uda_report(task.predictor.encoder, evaluator, lat.predictor.evaluator, dm.store,
                      test_names, ood, cfg)


@torch.no_grad()
def _probs(fn, x: torch.Tensor, batch: int = 256) -> np.ndarray:
    return np.concatenate([torch.sigmoid(fn(x[i:i + batch])).reshape(-1).numpy()
                           for i in range(0, len(x), batch)])


def uda_report(encoder, image_evaluator, latent_evaluator, store: EpisodeStore,
               test_names: list[str], ood: EpisodeStore | None, cfg: UDAConfig
               ) -> dict[str, float]:
    """F1/FPR of the three evaluators on Normal, OOD and Mix frames (labels: phi(x_t))."""
    rng = np.random.default_rng(cfg.seed)
    encoder.eval()
    image_evaluator.eval()
    latent_evaluator.eval()
    normal_x, normal_y = _frames(store, test_names, cfg.samples, rng)
    normal = uint8_to_chw(normal_x)
    with torch.no_grad():
        decoded = encoder.decode(encoder.encode(normal))
    ood_parts, ood_labels = [decoded], [normal_y]
    if ood is not None:
        sx, sy = _frames(ood, ood.names(), cfg.samples, rng)
        ood_parts.append(uint8_to_chw(sx))
        ood_labels.append(sy)
    sets = {"normal": (normal, normal_y),
            "ood": (torch.cat(ood_parts), np.concatenate(ood_labels))}
    sets["mix"] = (torch.cat([sets["normal"][0], sets["ood"][0]]),
                   np.concatenate([sets["normal"][1], sets["ood"][1]]))
    memo = MEMO(image_evaluator, views=cfg.views, lr=cfg.lr, steps=cfg.steps,
                adapt=cfg.adapt, seed=cfg.seed)
    evaluators = {
        "image": lambda x: _probs(image_evaluator, x),
        "latent": lambda x: _probs(lambda b: latent_evaluator(encoder.encode(b)[:, None]), x),
        "memo_image": lambda x: memo.predict(x).numpy(),
    }
    out: dict[str, float] = {}
    cache: dict[tuple[str, str], np.ndarray] = {}
    for ev, fn in evaluators.items():
        for split in ("normal", "ood"):
            cache[(ev, split)] = fn(sets[split][0])
        cache[(ev, "mix")] = np.concatenate([cache[(ev, "normal")], cache[(ev, "ood")]])
        for split, (_, y) in sets.items():
            pred = cache[(ev, split)] > 0.5
            out[f"uda/{ev}/{split}_f1"] = f1_score(y, pred)
            out[f"uda/{ev}/{split}_fpr"] = false_positive_rate(y, pred)
    out["uda/samples_normal"] = float(len(sets["normal"][1]))
    out["uda/samples_ood"] = float(len(sets["ood"][1]))
    return out
