"""``python -m safepred.export``: a fitted monitor as a bundle that runs without torch.

    python -m safepred.export --model_uri models:/safepred-donkey@champion --out bundle/

The bundle is a folder: the networks as ONNX graphs and everything else as plain data.

- ``encoder.onnx``: frames (N, 3, S, S) in [0, 1] and the running mean and variance of
  each batch-norm layer -> latents (N, D). The statistics are inputs so the runtime can
  adapt them to the stream of frames (``monitor.adapt``) as the torch monitor does.
- ``observe.onnx`` (an encoder with batch norm): frames (B, 3, S, S) -> each layer's batch
  mean and unbiased variance (the encoder in batch-statistics mode), what one adaptation
  step moves the running statistics towards.
- ``head.onnx``: latents (B, m, D) and actions (B, m, A) -> raw P(safe) (B, K); a
  predictor without an encoder is one graph, ``predictor.onnx``: frames (B, m, 3, S, S)
  and actions -> raw P(safe).
- ``monitor.json``: horizons, window, image size, what the model is, the post-processor
  (calibrators as lookup tables on a fine logit grid, conformal bounds, alarm thresholds, the shift
  score, the valid input domain: the arrays the torch monitor saves) and the fitted
  batch-norm statistics.
- ``SHA256SUMS``: the SHA-256 of every other file, ``monitor.json`` included, in
  ``sha256sum`` format (``sha256sum -c SHA256SUMS`` checks it too); the runtime checks it
  on load and refuses a bundle whose files differ.

``safepred.runtime.OnnxMonitor.load(out)`` runs it with numpy and onnxruntime. MEMO
(``monitor.memo``) needs gradients, so the runtime scores without it; export says so.
The folder is written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import sys
import warnings
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch
from torch import nn

import safepred
from safepred.cli import make_parser, parse
from safepred.console import quiet
from safepred.errors import ConfigError, DataError, run_main
from safepred.runtime import SUMS, encode_arrays, sha256

#: the bundle's format (``monitor.json`` says which it is)
BUNDLE = "safepred-bundle/2"
OPSET = 17


class _Norm(nn.Module):
    """A batch-norm layer whose statistics come from outside: ``stats`` (the running mean
    and variance, graph inputs) or, with ``observe``, the batch itself (recorded)."""

    def __init__(self, bn: nn.modules.batchnorm._BatchNorm) -> None:
        super().__init__()
        self.weight, self.bias, self.eps = bn.weight, bn.bias, bn.eps
        self.stats: tuple[torch.Tensor, torch.Tensor] | None = None
        self.observed: list[torch.Tensor] = []

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dims = [0] + list(range(2, x.dim()))
        shape = [1, -1] + [1] * (x.dim() - 2)
        if self.stats is None:  # batch statistics: what one adaptation step sees
            mean = x.mean(dims)
            var = x.var(dims, unbiased=False)
            n = x.numel() // x.shape[1]
            self.observed = [mean, var * (n / max(n - 1, 1))]
        else:
            mean, var = self.stats
        x = (x - mean.view(shape)) / torch.sqrt(var.view(shape) + self.eps)
        return x * self.weight.view(shape) + self.bias.view(shape)


def _used_norms(encoder: nn.Module, image_size: int) -> list[str]:
    """The names of the batch-norm layers ``encode`` runs through, in order."""
    order: list[str] = []
    hooks = [m.register_forward_hook(lambda mod, i, o, name=name: order.append(name))
             for name, m in encoder.named_modules()
             if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    try:
        with torch.no_grad():
            encoder.encode(torch.zeros(2, 3, image_size, image_size))
    finally:
        for h in hooks:
            h.remove()
    return order


def _with_norms(encoder: nn.Module, names: list[str]) -> tuple[nn.Module, list[_Norm]]:
    """A copy of ``encoder`` with each named batch-norm layer replaced by a ``_Norm``."""
    encoder = copy.deepcopy(encoder).eval()
    norms = []
    for name in names:
        parent_name, _, attr = name.rpartition(".")
        parent = encoder.get_submodule(parent_name) if parent_name else encoder
        norm = _Norm(getattr(parent, attr))
        setattr(parent, attr, norm)
        norms.append(norm)
    return encoder, norms


class _Encode(nn.Module):
    def __init__(self, encoder: nn.Module, norms: list[_Norm]) -> None:
        super().__init__()
        self.encoder, self.norms = encoder, norms

    def forward(self, frames: torch.Tensor, *stats: torch.Tensor) -> torch.Tensor:
        for i, norm in enumerate(self.norms):
            norm.stats = (stats[2 * i], stats[2 * i + 1])
        return self.encoder.encode(frames)


class _Observe(nn.Module):
    def __init__(self, encoder: nn.Module, norms: list[_Norm]) -> None:
        super().__init__()
        self.encoder, self.norms = encoder, norms

    def forward(self, frames: torch.Tensor) -> tuple[torch.Tensor, ...]:
        for norm in self.norms:
            norm.stats = None
        self.encoder.encode(frames)
        return tuple(t for norm in self.norms for t in norm.observed)


class _Head(nn.Module):
    def __init__(self, predictor: nn.Module) -> None:
        super().__init__()
        self.predictor = predictor

    def forward(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.predictor.forward_latents(latents, actions))


class _Whole(nn.Module):
    def __init__(self, predictor: nn.Module) -> None:
        super().__init__()
        self.predictor = predictor

    def forward(self, images: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.predictor(images, actions))


def _onnx(module: nn.Module, args: tuple, path: Path, inputs: list[str], outputs: list[str],
          dynamic: dict[str, dict[int, str]]) -> None:
    fast = torch.backends.mha.get_fastpath_enabled()
    # the Transformer's fused inference kernel has no ONNX form: trace the plain ops
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            torch.onnx.export(module, args, str(path), input_names=inputs,
                              output_names=outputs, dynamic_axes=dynamic, opset_version=OPSET,
                              dynamo=False)
    except Exception as exc:  # the exporter's errors are pages long
        reason = str(exc).strip().splitlines()[0][:200]
        raise DataError(f"{path.stem}: this predictor has an operation ONNX cannot express "
                        f"({reason}); deploy it with the torch monitor (safepred.load)") from None
    finally:
        torch.backends.mha.set_fastpath_enabled(fast)


def export(monitor, out: str | Path) -> Path:
    """Write ``monitor`` (a ``SafetyMonitor``) as a bundle folder ``out`` (module doc)."""
    out = Path(out)
    if out.exists() and not (out / "monitor.json").is_file():
        raise DataError(f"{out} exists and is not a safepred bundle; choose a new folder "
                        "(an existing bundle is replaced)")
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    m, s, a_dim = monitor.window, monitor.image_size, monitor.action_dim
    norm = getattr(monitor, "norm", None)
    with norm.fitted() if norm is not None else nullcontext():  # never adapted statistics
        predictor = copy.deepcopy(monitor.predictor).eval()
    graphs: dict[str, str] = {}
    norm_state = None
    try:
        if predictor.encoder is not None:
            names = _used_norms(predictor.encoder, s)
            encoder, norms = _with_norms(predictor.encoder, names)
            bns = [predictor.encoder.get_submodule(n) for n in names]
            stats = [t for bn in bns for t in (bn.running_mean.clone(), bn.running_var.clone())]
            frames = torch.zeros(2, 3, s, s)
            stat_names = [f"{kind}{i}" for i in range(len(names)) for kind in ("mean", "var")]
            _onnx(_Encode(encoder, norms), (frames, *stats), tmp / "encoder.onnx",
                  ["frames", *stat_names], ["latents"],
                  {"frames": {0: "n"}, "latents": {0: "n"}})
            graphs["encoder"] = "encoder.onnx"
            if names:
                _onnx(_Observe(encoder, norms), (torch.rand(4, 3, s, s),), tmp / "observe.onnx",
                      ["frames"], stat_names, {"frames": {0: "n"}})
                graphs["observe"] = "observe.onnx"
            norm_state = {"layers": names, "momentum": monitor.postprocessor.alarm.config
                          .adapt_momentum, "batch": 8,
                          "fitted": [t.numpy().astype(np.float32) for t in stats]}
            d = predictor.encoder.latent_dim
            _onnx(_Head(predictor), (torch.zeros(2, m, d), torch.zeros(2, m, a_dim)),
                  tmp / "head.onnx", ["latents", "actions"], ["p_safe"],
                  {"latents": {0: "b"}, "actions": {0: "b"}, "p_safe": {0: "b"}})
            graphs["head"] = "head.onnx"
        else:
            _onnx(_Whole(predictor), (torch.zeros(2, m, 3, s, s), torch.zeros(2, m, a_dim)),
                  tmp / "predictor.onnx", ["images", "actions"], ["p_safe"],
                  {"images": {0: "b"}, "actions": {0: "b"}, "p_safe": {0: "b"}})
            graphs["predictor"] = "predictor.onnx"
        post = monitor.postprocessor.state()
        memo = post.get("memo", "off")
        post["memo"] = "off"
        meta = {"format": BUNDLE, "safepred": safepred.__version__,
                "horizons": [int(k) for k in monitor.horizons], "window": int(m),
                "image_size": int(s), "action_dim": int(a_dim),
                "info": json.loads(json.dumps(monitor.info, default=str)),
                "postprocessor": encode_arrays(post), "norm": encode_arrays(norm_state),
                "graphs": graphs,
                "memo_dropped": memo != "off"}
        (tmp / "monitor.json").write_text(json.dumps(meta))
        files = sorted([*graphs.values(), "monitor.json"])
        (tmp / SUMS).write_text("".join(f"{sha256(tmp / f)}  {f}\n" for f in files))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def parser():
    """``safepred export``'s parser."""
    p = make_parser("python -m safepred.export", __doc__)
    p.add_argument("--model_uri", type=str, required=True,
                   help="models:/safepred-<system>@champion, runs:/<id>/model or a monitor file")
    p.add_argument("--out", type=str, default="bundle",
                   help="the bundle folder to write (an existing bundle there is replaced)")
    return p


def _main(argv: list[str] | None) -> Path:
    args = parse(parser(), argv)
    if not args.out:
        raise ConfigError("--out must name a folder")
    monitor = safepred.load(args.model_uri)
    out = export(monitor, args.out)
    meta = json.loads((out / "monitor.json").read_text())
    size = sum(p.stat().st_size for p in out.iterdir()) / 1e6
    print(f"[safepred] exported {args.model_uri} to {out}/ ({', '.join(meta['graphs'].values())}"
          f", monitor.json; {size:.1f} MB); load it with "
          f"safepred.runtime.OnnxMonitor.load({str(out)!r})")
    if meta["memo_dropped"]:
        print("[safepred] the model adapts by MEMO (monitor.memo), which needs gradients: the "
              "runtime scores without it", file=sys.stderr)
    return out


def main(argv: list[str] | None = None) -> int:
    """Export a fitted monitor; prints where the bundle went and what it holds."""
    quiet()
    return run_main(_main, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    raise SystemExit(main())
