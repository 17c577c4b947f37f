"""The state-oracle ceiling beside a registered pixel model, and where the pixels lose it.

``safepred.oracle`` fits a privileged classifier on the last m true states and actions of
the fit's train windows and scores its test windows (the fit logs it as ``oracle/*``).
This script sets a registered pixel model's raw P(safe) on the same windows beside it
(what its ``test/f1_k*`` read: both trained class-balanced, neither calibrated). Per
horizon: AUROC, F1 and FPR at P(safe) > 0.5 (the task's decision rule), the FPR at the
threshold where safe recall is 0.9, Brier score, and the share of the oracle's margin over
chance that the pixel model reaches ((AUROC - 0.5) / (oracle AUROC - 0.5)).

A probe then asks where the pixels lose the state: per recorded state variable, the R²
on the test windows of a regression fitted on the train windows, from the pixel model's
latent of the window's last frame, from the latents of the whole window (linear, and
gradient-boosted), and from the window's frames themselves (grey, halved, linear). A
variable the frames show but the latents do not is lost in the encoder.

    python benchmarks/oracle.py --config conf/cartpole.yaml \\
        --model models:/safepred-cartpole@champion
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from sklearn.ensemble import HistGradientBoostingRegressor
from sklearn.linear_model import RidgeCV
from sklearn.metrics import r2_score

import safepred
from safepred.fit import make_cli
from safepred.oracle import oracle_scores, ranking_metrics, window_rows


def grey_half(images: np.ndarray) -> np.ndarray:
    """uint8 frames (T, S, S, 3) -> grey frames at half size, flattened (T, S*S/4) in [0, 1]."""
    g = images.astype(np.float32).mean(-1) / 255.0
    t, h, w = g.shape
    g = g[:, :h // 2 * 2, :w // 2 * 2].reshape(t, h // 2, 2, w // 2, 2)
    return g.mean((2, 4)).reshape(t, -1)


def probe(eps, names: tuple[str, ...], encoder: torch.nn.Module, train, test,
          seed: int) -> list[tuple[str, float, float, float, float]]:
    """Per state variable: R² on the test windows from the last frame's latent, the
    window's latents (ridge, gradient boosting) and the window's grey frames (ridge)."""
    from safepred.staging import encode_fn

    encode = encode_fn(encoder)  # what the latent cache stores, batch by batch
    latents, pixels, states = [], [], []
    for ep in eps:
        images = np.asarray(ep.images)
        latents.append(np.concatenate([encode(images[i:i + 256])[0]
                                       for i in range(0, len(images), 256)]))
        pixels.append(grey_half(images))
        states.append(np.asarray(ep.states, np.float32))
    w, wt = train.windows, test.windows
    sel = ((w.episode[train.indices], w.end[train.indices]),
           (wt.episode[test.indices], wt.end[test.indices]))
    m = w.window
    last = [window_rows(latents, e, t, 1) for e, t in sel]
    win = [window_rows(latents, e, t, m) for e, t in sel]
    pix = [window_rows(pixels, e, t, m) for e, t in sel]
    y = [window_rows(states, e, t, 1) for e, t in sel]
    alphas = np.logspace(-3, 3, 7)
    # one ridge per input over every state variable at once (each its own alpha)
    ridge = [RidgeCV(alphas=alphas, alpha_per_target=True).fit(a[0], y[0]).predict(a[1])
             for a in (last, win, pix)]
    rows = []
    for j, name in enumerate(names):
        ye = y[1][:, j]
        hgb = HistGradientBoostingRegressor(random_state=seed).fit(win[0], y[0][:, j])
        rows.append((name, r2_score(ye, ridge[0][:, j]), r2_score(ye, ridge[1][:, j]),
                     r2_score(ye, hgb.predict(win[1])), r2_score(ye, ridge[2][:, j])))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--model", default=None, help="the pixel model to set beside it")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--probe", action=argparse.BooleanOptionalAction, default=True,
                    help="probe the latents for the true state (--no-probe: the table only)")
    args = ap.parse_args()
    dm = make_cli(["--config", args.config]).datamodule  # the data exist: nothing collected
    dm.setup()
    store = dm.store
    scores = oracle_scores(dm, args.seed)
    if scores is None:
        raise SystemExit(f"{store.root} records no true states: the oracle needs a simulator")
    eps = [store.load(n) for n in dm.names]
    train, test = dm.datasets["train"], dm.datasets["test"]
    wt = test.windows
    pixel = monitor = None
    if args.model:
        monitor = safepred.load(args.model)
        raw = {}
        for e in np.unique(wt.episode[test.indices]):
            ep = eps[e]
            raw[e] = monitor.predict_episode(np.asarray(ep.images), np.asarray(ep.actions))["raw"]
        pixel = np.stack([raw[e][t - monitor.window + 1] for e, t in
                          zip(wt.episode[test.indices], wt.end[test.indices], strict=True)])
    print(f"{len(np.unique(train.windows.episode[train.indices]))} train episodes "
          f"({len(train)} windows), {len(np.unique(wt.episode[test.indices]))} test "
          f"episodes; state {eps[0].states.shape[1]} numbers, action {eps[0].actions.shape[1]}")
    names = ("auroc", "f1", "fpr", "fpr_at_recall90", "brier")
    print("| k | test windows (unsafe) | oracle AUROC | F1 | FPR | FPR at safe recall 0.9 "
          "| Brier | pixel AUROC | F1 | FPR | FPR at safe recall 0.9 | Brier "
          "| share of the oracle's margin |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for j, k in enumerate(wt.horizons):
        if k not in scores:
            continue
        p, y = scores[k]
        a = ranking_metrics(p, y)
        row = (f"| {k} | {len(y)} ({1 - y.mean():.2f}) | "
               + " | ".join(f"{a[n]:.3f}" for n in names) + " |")
        if pixel is not None:
            b = ranking_metrics(pixel[wt.known[test.indices, j], j], y)
            row += (" " + " | ".join(f"{b[n]:.3f}" for n in names)
                    + f" | {(b['auroc'] - 0.5) / (a['auroc'] - 0.5):.2f} |")
        else:
            row += " | | | | | |"
        print(row)
    if args.probe and pixel is not None and monitor.predictor.encoder is not None:
        names = tuple(store.manifest.get("state_names") or
                      (f"s{i}" for i in range(eps[0].states.shape[1])))
        print("\nprobe: R² on the test windows, per state variable (at the window's last step)")
        print("| state | latent, last frame | latents, window | latents, window (boosted) "
              "| grey frames, window |")
        print("|---|---|---|---|---|")
        for name, *r in probe(eps, names, monitor.predictor.encoder, train, test, args.seed):
            print(f"| {name} | " + " | ".join(f"{v:.3f}" for v in r) + " |")


if __name__ == "__main__":
    main()
