"""Training overhead and memory, measured side by side in one run.

1. images/s of a Lightning fit vs a plain PyTorch loop on the same 64x64 VAE and the same
   batches (target ratio >= 0.95); each is timed three times, alternating, best of three.
2. Peak memory of a training run on an episode store larger than 2 GB (memory-mapped):
   peak RSS (VmHWM, which also counts file pages the mapping touched) and anonymous
   memory (RssAnon, what the process actually allocated) against the dataset's size.

    python benchmarks/train_overhead.py [--steps 60] [--gb 2.2]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, TensorDataset

from safepred.models import MonolithicSequence
from safepred.tasks import task_for


class _ImagesAsWindows(TensorDataset):
    def __getitem__(self, i):
        (x,) = super().__getitem__(i)
        return {"images": x[None], "labels": torch.zeros(1)}


def _task():
    torch.manual_seed(0)
    task = task_for(MonolithicSequence(1, 64, 2, latent_dim=32), [1])
    task.stage = "encoder"
    return task


def plain_loop(loader, steps: int) -> float:
    task = _task()
    opt = torch.optim.Adam(task.predictor.encoder.parameters(), lr=1e-3)
    task.train()
    n, start = 0, time.perf_counter()
    it = iter(loader)
    for _ in range(steps):
        batch = next(it)
        task._check(batch)  # the same per-step work as SafetyTask.training_step
        loss = task.current.loss(task.predictor, batch)[0]
        opt.zero_grad()
        loss.backward()
        opt.step()
        n += len(batch["images"])
    return n / (time.perf_counter() - start)


class _Timer(L.Callback):
    def on_train_start(self, trainer, pl_module):
        self.start = time.perf_counter()

    def on_train_end(self, trainer, pl_module):
        self.elapsed = time.perf_counter() - self.start


def lightning_fit(loader, steps: int) -> float:
    task = _task()
    task.configure_optimizers = lambda: torch.optim.Adam(  # same optimiser, no LR schedule
        task.predictor.encoder.parameters(), lr=1e-3)
    timer = _Timer()
    trainer = L.Trainer(max_steps=steps, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False,
                        accelerator="cpu", limit_val_batches=0, callbacks=[timer])
    trainer.fit(task, loader)
    return steps * loader.batch_size / timer.elapsed


def overhead(steps: int) -> None:
    images = torch.rand(steps * 64, 3, 64, 64)
    loader = DataLoader(_ImagesAsWindows(images), batch_size=64, shuffle=False)
    plain, light = [], []
    for _ in range(3):
        plain.append(plain_loop(loader, steps))
        light.append(lightning_fit(loader, steps))
    p, lt = max(plain), max(light)
    print(f"64x64 VAE, batch 64, {steps} steps: plain loop {p:.0f} img/s, Lightning {lt:.0f} "
          f"img/s, ratio {lt / p:.3f}")


MEMORY_CHILD = r"""
import sys, lightning as L, torch
from safepred.data.datamodule import SequenceDataModule
from safepred.models import MonolithicCNN
from safepred.tasks import task_for
root, batches = sys.argv[1], int(sys.argv[2])
dm = SequenceDataModule(root, window=4, horizons=[10], batch_size=64, num_workers=0)
dm.setup()
task = task_for(MonolithicCNN(1, 64, 2), [10])
trainer = L.Trainer(max_epochs=1, limit_train_batches=batches, limit_val_batches=2,
                    logger=False, enable_checkpointing=False, enable_progress_bar=False,
                    enable_model_summary=False, accelerator="cpu")
trainer.fit(task, dm.train_dataloader(), dm.val_dataloader())
status = dict(l.split(":", 1) for l in open("/proc/self/status") if ":" in l)
print(status["VmHWM"].strip(), "|", status["RssAnon"].strip())
"""


def memory(gb: float, batches: int) -> None:
    from safepred.data.store import Episode, EpisodeStore

    frame = 64 * 64 * 3
    per_ep = 2000
    episodes = max(8, int(np.ceil(gb * 1e9 / (frame * per_ep))))
    with tempfile.TemporaryDirectory(dir=".") as tmp:
        store = EpisodeStore.create(tmp, {"image_shape": [64, 64, 3], "action_dim": 2})
        rng = np.random.default_rng(0)
        for e in range(episodes):
            imgs = rng.integers(0, 255, (per_ep, 64, 64, 3), dtype=np.uint8)
            safe = (rng.random(per_ep) > 0.3).astype(np.uint8)
            store.write_episode(e, Episode(imgs, np.zeros((per_ep, 2), np.float32),
                                           np.zeros((per_ep, 1), np.float32), safe, {}))
        size = sum(p.stat().st_size for p in Path(tmp).rglob("images.npy"))
        out = subprocess.run([sys.executable, "-c", MEMORY_CHILD, tmp, str(batches)],
                             capture_output=True, text=True)
        if out.returncode:
            raise SystemExit(out.stderr[-2000:])
        out = out.stdout.strip()
    hwm, anon = (x.strip() for x in out.splitlines()[-1].split("|"))
    hwm_gb, anon_gb = int(hwm.split()[0]) / 1e6, int(anon.split()[0]) / 1e6
    print(f"dataset {size / 1e9:.2f} GB on disk; training {batches} batches of 64 windows: "
          f"peak RSS {hwm_gb:.2f} GB ({hwm_gb / (size / 1e9):.2f}x dataset), "
          f"anonymous memory {anon_gb:.2f} GB ({anon_gb / (size / 1e9):.2f}x dataset)")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--gb", type=float, default=2.2)
    parser.add_argument("--batches", type=int, default=200)
    args = parser.parse_args()
    torch.set_num_threads(2)
    overhead(args.steps)
    memory(args.gb, args.batches)


if __name__ == "__main__":
    main()
