"""What the Ray path of a sweep costs against the sequential one, on one worker, side by
side in one run (absolute times are noisy here).

The same small sweep (Donkey, ``--variants`` x ``--seeds`` child fits, each collecting,
training, calibrating, bounding and testing from nothing in a data root of its own) runs
twice: one child after another in this process, and as Ray tasks on a Ray instance
started for it with one worker of all ``--cpus`` (``--executor ray --ray.cpus``, the
CPUs the sequential fit's torch threads use; the Ray start counted). Printed: both wall
times, Ray's start, their ratio (target <= 1.10), that time split into what comes before
the first child starts and the children's own fits (from their MLflow runs), and whether
the children's cal and test metrics agree.

    python benchmarks/cluster.py [--variants cnn lstm] [--seeds 2] [--epochs 4] [--cpus 2]
        [--episodes 12]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import mlflow  # noqa: E402
import torch  # noqa: E402
import yaml  # noqa: E402


def config(root: Path, epochs: int, episodes: int = 12) -> dict:
    """A Donkey fit of a minute or so on a 2-core CPU (more with more ``episodes``)."""
    return {
        "seed_everything": 0,
        "collect": {"system": "donkey", "root": str(root), "episodes": episodes, "max_steps": 120,
                    "image_size": 32, "eval_episodes": 30, "eval_max_steps": 80,
                    "progress": False,
                    "distill": {"iterations": 1, "episodes_per_iteration": 2,
                                "max_steps": 60, "epochs": 1},
                    "controllers": [{"kind": "distilled"},
                                    {"kind": "distilled", "noise": 0.5}]},
        "data": {"horizons": [5, 10], "window": 3, "batch_size": 32},
        "model": {"predictor": {"class_path": "safepred.models.MonolithicSequence",
                                "init_args": {"latent_dim": 16, "hidden": 16}}},
        "trainer": {"max_epochs": epochs, "accelerator": "cpu", "enable_progress_bar": False,
                    "enable_model_summary": False},
    }


def children(uri: str) -> tuple[dict, float, float]:
    """The finished children's cal and test metrics, the seconds from the sweep's parent
    run to the first child's start, and the children's summed fit seconds."""
    client = mlflow.MlflowClient(uri)
    exp = client.get_experiment_by_name("donkey-sweeps")
    runs = client.search_runs([exp.experiment_id])
    kids = [r for r in runs if "variant" in r.data.tags and r.info.status == "FINISHED"]
    parent = min(r.info.start_time for r in runs if "variant" not in r.data.tags)
    first = (min(r.info.start_time for r in kids) - parent) / 1000
    fitting = sum(r.info.end_time - r.info.start_time for r in kids) / 1000
    return ({(r.data.tags["variant"], r.data.tags["seed"]):
             {k: v for k, v in r.data.metrics.items() if k.startswith(("cal/", "test/"))}
             for r in kids}, first, fitting)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", nargs="+", default=["cnn", "lstm"])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=12,
                    help="training drives each child collects (longer children with more)")
    ap.add_argument("--cpus", type=int, default=torch.get_num_threads(),
                    help="the one worker's CPUs (default: the sequential fit's threads)")
    args = ap.parse_args()
    from safepred import sweep as sweep_module
    from safepred.cluster import ray_module

    ray = ray_module()
    work = Path(tempfile.mkdtemp(prefix="safepred-cluster-bench-"))
    times, metrics, first, fitting, started = {}, {}, {}, {}, 0.0
    for executor in ("local", "ray"):
        folder = work / executor
        folder.mkdir()
        path = folder / "sweep.yaml"
        path.write_text(yaml.safe_dump(config(folder / "data", args.epochs, args.episodes)))
        uri = f"sqlite:///{folder}/mlflow.db"
        os.environ["MLFLOW_TRACKING_URI"] = uri
        argv = ["--config", str(path), "--variants", f"[{','.join(args.variants)}]",
                "--seeds", str(args.seeds), "--name", "bench"]
        start = time.perf_counter()
        if executor == "ray":
            # Ray runs its workers at nice 15 (``worker_niceness``), behind every other
            # process: beside other jobs that, not Ray, would set the ratio
            os.environ.setdefault("RAY_worker_niceness", "0")
            ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False)
            started = time.perf_counter() - start
            argv += ["--executor", "ray", "--ray.cpus", str(args.cpus)]
        sweep_module.sweep(argv)
        times[executor] = time.perf_counter() - start
        metrics[executor], first[executor], fitting[executor] = children(uri)
        if executor == "ray":
            ray.shutdown()
    n = len(args.variants) * args.seeds
    same = metrics["local"] == metrics["ray"]
    print(f"\n{n} child fits, {args.epochs} epochs (at most) and {args.episodes} training "
          "drives each, data roots of their own")
    print(f"  sequential, in this process     {times['local']:7.1f} s")
    print(f"  Ray tasks, one worker ({args.cpus} CPUs)  {times['ray']:7.1f} s  (Ray's start "
          f"included: {started:.1f} s)")
    print(f"  ratio Ray / sequential          {times['ray'] / times['local']:7.3f}"
          "  (target <= 1.10)")
    print("  of which: to the first child's start (the collection; on Ray also a worker's "
          f"start and imports) {first['local']:.1f} s and {first['ray']:.1f} s; the "
          f"children's fits {fitting['local']:.1f} s and {fitting['ray']:.1f} s (ratio "
          f"{fitting['ray'] / fitting['local']:.3f})")
    print(f"  children's cal and test metrics identical: {same}")


if __name__ == "__main__":
    main()
