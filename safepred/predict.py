"""``python -m safepred.predict``: run a fitted pipeline over recorded Tub v2 drives.

    python -m safepred.predict --model models:/safepred-donkey@champion \\
        --tub path/to/tub --out predictions.csv [--label.key pos/cte --label.threshold 0.35]

Every frame whose window of m frames is complete gets, per horizon k, the calibrated
P(safe at t+k), its conformal interval and the safe/unsafe label, one CSV row per frame
(written to a temporary name and renamed when complete). Given a label source (a record
key or a ``Filename,Label`` CSV), the true safety at t+k is added and F1, FPR, ECE and
Brier per horizon are printed: an evaluation of the model on drives it never saw. The
truth is failure-aware, as in training: a drive whose tub records that it ended in a
failure (``end: failure`` in the tub's metadata, as simulated drives do) counts every step
after its end as unsafe; otherwise a horizon past the end of the recording is unknown and
left out. The metrics also give the observed safe fraction per band of predicted P(safe)
(``reliability_k*``) and of the windows called at least 0.95 safe (``safe_at_p95_k*``).
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from safepred.atomic import atomic_path, remove_stale
from safepred.cli import make_parser, parse
from safepred.console import quiet
from safepred.data.tubs import TubLabelConfig, record_label, session_arrays, tub_sessions
from safepred.data.windows import future_labels
from safepred.errors import DataError, run_main
from safepred.evaluation import Drive, episode_metrics, episode_table, window_metrics
from safepred.monitor import SafetyMonitor
from safepred.registry import load
from safepred.systems.donkey.tub import TubReader, read_label_csv


def predict_session(monitor: SafetyMonitor, images: np.ndarray, actions: np.ndarray,
                    batch: int = 512, mount=None) -> dict[str, np.ndarray]:
    """Results for the windows ending at steps m-1..T-1 of one drive, each (T-m+1, K);
    ``mount``: the camera mount's check carried over from earlier drives of the same
    deployment (``MonitorLoop.mount_tracker``)."""
    return monitor.predict_episode(images, actions, batch, mount=mount)


def predict_tubs(monitor: SafetyMonitor, tubs: list[str], out: str | Path,
                 label: TubLabelConfig | None = None, progress: bool = True
                 ) -> dict[str, Any]:
    """Write per-frame predictions of ``tubs`` to ``out``; metrics if ``label`` is given.
    The tubs are one car's drives, in the order given: what the monitor learns of its
    camera's mount over one carries to the next (``monitor.mount``)."""
    csv_labels = read_label_csv(label.csv) if label is not None and label.csv else None
    out = Path(out)
    ks = monitor.horizons
    header = ["tub", "session", "index", "image"]
    for k in ks:
        header += [f"p_safe_k{k}", f"lower_k{k}", f"upper_k{k}", f"safe_k{k}"]
        if label is not None:
            header.append(f"true_k{k}")
    scores: list[list[np.ndarray]] = [[] for _ in ks]
    truths: list[list[np.ndarray]] = [[] for _ in ks]
    drives: list[Drive] = []  # the served alarm per drive, where the truth is known
    rows = 0
    mount = monitor.mount_tracker()
    # temps of the older ``.<name>.tmp-<pid>`` naming, left by a run that died
    remove_stale(out.parent, f".{out.name}.tmp-")
    # atomic_path removes this run's temp when it raises (no rows included)
    with atomic_path(out) as tmp:
        with open(tmp, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(header)
            for path in tqdm(tubs, desc="predict", disable=not progress):
                reader = TubReader(path)
                for sid, recs in tub_sessions(reader).items():
                    images, actions = session_arrays(reader, recs, monitor.image_size)
                    res = predict_session(monitor, images, actions, mount=mount)
                    if not res:
                        continue
                    safe = None if label is None else np.array(
                        [record_label(r, label, csv_labels, f"tub {path}", reader.path.name)
                         for r in recs])
                    start = monitor.window - 1
                    ends = np.arange(start, len(recs))
                    # a drive recorded as ending in a failure is absorbing: later steps unsafe
                    failure = reader.metadata.get("end") == "failure"
                    truth, known = (None, None) if safe is None else future_labels(
                        safe, ks, monitor.info.get("label", "at"), ends, failure)
                    for i in range(len(res["p_safe"])):
                        t = start + i
                        row: list[Any] = [str(path), sid, recs[t].get("_index", t),
                                          recs[t].get("cam/image_array", "")]
                        for j in range(len(ks)):
                            row += [f"{res['p_safe'][i, j]:.6f}", f"{res['lower'][i, j]:.6f}",
                                    f"{res['upper'][i, j]:.6f}", int(res["safe"][i, j])]
                            if truth is not None:
                                row.append(int(truth[i, j]) if known[i, j] else "")
                        writer.writerow(row)
                        rows += 1
                    if truth is not None:
                        drives.append(Drive.answering(res["alarm"], ends,
                                                      ~np.asarray(safe, bool), failure))
                        for j in range(len(ks)):
                            scores[j].append(res["p_safe"][known[:, j], j])
                            truths[j].append(truth[known[:, j], j])
        if rows == 0:
            raise DataError(f"no drive in {tubs} holds a full window of {monitor.window} "
                            "frames; record longer drives or use a model with a shorter "
                            "window")
    metrics: dict[str, Any] = {"frames": float(rows)}
    if label is not None:
        for j, k in enumerate(ks):
            g = np.concatenate(scores[j]) if scores[j] else np.zeros(0)
            y = np.concatenate(truths[j]) if truths[j] else np.zeros(0)
            if len(g) == 0:
                continue
            confident = g >= 0.95
            metrics.update({f"{name}_k{k}": v for name, v in window_metrics(
                g, y, threshold=monitor.threshold,
                keys=("f1", "fpr", "ece", "brier", "unsafe_fraction")).items()})
            metrics.update({f"samples_k{k}": float(len(g)),
                            # how safe the windows called >= 0.95 safe truly are
                            f"samples_p95_k{k}": float(confident.sum()),
                            f"safe_at_p95_k{k}": float(y[confident].mean())
                            if confident.any() else float("nan"),
                            f"reliability_k{k}": reliability_table(g, y)})
        metrics.update(episode_metrics(drives, list(ks)))  # a tub's frame rate: not known
    return metrics


def reliability_table(g: np.ndarray, y: np.ndarray, edges=(0, .5, .8, .9, .95, .99, 1.0)
                      ) -> list[dict[str, float]]:
    """Observed safe fraction of the windows in each band of predicted P(safe)."""
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = (g >= lo) & ((g < hi) if hi < 1 else (g <= hi))
        if sel.any():
            rows.append({"p_safe": f"[{lo}, {hi}{']' if hi == 1 else ')'}",
                         "windows": int(sel.sum()), "mean_p_safe": round(float(g[sel].mean()), 4),
                         "observed_safe": round(float(y[sel].mean()), 4)})
    return rows


def parser():
    """``python -m safepred.predict``'s parser."""
    p = make_parser("python -m safepred.predict", __doc__)
    p.add_argument("--model", type=str, required=True,
                   help="models:/safepred-donkey@champion, runs:/<id>/model or a saved monitor")
    p.add_argument("--tub", type=str, nargs="+", required=True,
                   help="Tub v2 folder(s): several after one --tub (a shell glob works)")
    p.add_argument("--out", type=str, default="predictions.csv", help="CSV file to write")
    p.add_argument("--label", type=TubLabelConfig | None, default=None,
                   help="where the true label comes from, to report F1 / FPR / ECE: "
                        "--label.key pos/cte --label.threshold 0.35, or --label.csv FILE")
    p.add_argument("--progress", type=bool, default=True, help="show a progress bar")
    return p


def _main(argv: list[str]) -> None:
    args = parse(parser(), argv)
    for tub in args.tub:
        if not Path(tub).is_dir():
            raise DataError(f"tub folder {tub} does not exist; pass a Tub v2 folder to --tub")
    monitor = load(args.model)
    metrics = predict_tubs(monitor, args.tub, args.out, args.label, progress=args.progress)
    table = episode_table(metrics, list(monitor.horizons))
    if table:
        print(table + "\n")
    print(json.dumps({"out": str(args.out), **metrics}, indent=2))


def main(argv: list[str] | None = None) -> int:
    quiet()
    return run_main(_main, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    raise SystemExit(main())
