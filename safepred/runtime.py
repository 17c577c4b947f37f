"""``OnnxMonitor``: the monitor on the car, in numpy and onnxruntime (no torch, no MLflow).

    from safepred.runtime import OnnxMonitor
    monitor = OnnxMonitor.load("bundle/")      # written by python -m safepred.export
    out = monitor.step(frame, action)          # the same API and outputs as SafetyMonitor

It runs a bundle (``safepred.export``) with the loop every monitor shares
(``safepred.loop.MonitorLoop``): the same input checks, valid input domain, post-processor,
delayed outcomes and online intervals as ``SafetyMonitor``, and, with ``monitor.adapt``,
the same adaptation of the encoder's batch-norm statistics to the stream of frames. MEMO
needs gradients and is not available here. Install with ``pip install onnxruntime numpy``
and ``pip install --no-deps`` of a safepred checkout or wheel (docs/user-guide.md, "On the
car").
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from safepred.calibration.alarm import ADAPT
from safepred.calibration.postprocess import PostProcessor
from safepred.errors import DataError
from safepred.loop import MonitorLoop

#: the bundle formats this runtime reads (``safepred.export.BUNDLE``)
FORMATS = ("safepred-bundle/2",)
#: the bundle's checksum file: the SHA-256 of every file it holds
SUMS = "SHA256SUMS"


def encode_arrays(value):
    """``value`` as JSON-ready data: every numpy array as ``{"__array__": ..., "dtype": ...}``
    (float64 values round-trip exactly through JSON's repr)."""
    if isinstance(value, np.ndarray):
        return {"__array__": value.tolist(), "dtype": str(value.dtype),
                "shape": list(value.shape)}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: encode_arrays(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [encode_arrays(v) for v in value]
    return value


def decode_arrays(value):
    """The inverse of ``encode_arrays``."""
    if isinstance(value, dict):
        if "__array__" in value:
            return np.asarray(value["__array__"], value["dtype"]).reshape(value["shape"])
        return {k: decode_arrays(v) for k, v in value.items()}
    if isinstance(value, list):
        return [decode_arrays(v) for v in value]
    return value


def sha256(path: Path) -> str:
    """The SHA-256 of a file, in hex."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _checksums(path: Path) -> dict[str, str]:
    """The bundle's ``SHA256SUMS`` as {file: sha256}."""
    file = path / SUMS
    fix = "export the model again with this version (python -m safepred.export)"
    if not file.is_file():
        raise DataError(f"{path} has no {SUMS}, so its files cannot be checked; {fix}")
    sums = {}
    for line in file.read_text().splitlines():
        digest, _, name = line.partition("  ")
        if len(digest) != 64 or not name:
            raise DataError(f"{file} is damaged (line {line[:80]!r}); {fix}")
        sums[name] = digest
    return sums


def _verify(path: Path, name: str, sums: dict[str, str]) -> None:
    """Refuse a bundle file that is missing, unlisted or differs from its checksum."""
    fix = "export the model again"
    file = path / name
    if name not in sums:
        raise DataError(f"{file} is not listed in {path / SUMS}; {fix}")
    if not file.is_file():
        raise DataError(f"{file} is missing from the bundle; {fix}")
    if sha256(file) != sums[name]:
        raise DataError(f"{file} is damaged or was edited (its SHA-256 differs from the one "
                        f"in {SUMS}); {fix}")


def _session(path: Path, threads: int):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


class OnnxMonitor(MonitorLoop):
    """A bundle's monitor (module doc); build it with ``load``."""

    def __init__(self, sessions: dict, meta: dict, threads: int = 1) -> None:
        post = PostProcessor.from_state(decode_arrays(meta["postprocessor"]))
        super().__init__(meta["horizons"], meta["window"], meta["image_size"],
                         meta["action_dim"], post, meta.get("info"),
                         encoded="encoder" in sessions)
        self.sessions, self.meta, self.threads = sessions, meta, threads
        norm = decode_arrays(meta.get("norm"))
        self._fitted = [np.asarray(t, np.float32) for t in norm["fitted"]] if norm else []
        self._momentum = float(norm["momentum"]) if norm else 0.1
        self._batch = int(norm["batch"]) if norm else 8
        self._stats = [t.copy() for t in self._fitted]
        self._buffer: list[np.ndarray] = []
        self._frames_seen = 0
        self.set_adaptation(post.alarm.config.adapt, self._momentum)

    @classmethod
    def load(cls, path: str | Path, threads: int = 1) -> OnnxMonitor:
        """Read a bundle folder; every file it reads (the graphs and ``monitor.json``) is
        checked against ``SHA256SUMS`` first.

        Args:
            path: the folder ``python -m safepred.export`` wrote.
            threads: onnxruntime's threads per graph (1: the car's loop owns the rest).

        Raises:
            DataError: not a bundle, one of another format, or a file that differs
                from its checksum.
        """
        path = Path(path)
        meta_path = path / "monitor.json"
        if not meta_path.is_file():
            raise DataError(f"{path} is not a safepred bundle (no monitor.json); write one "
                            "with python -m safepred.export --model_uri ... --out "
                            f"{path}")
        sums = _checksums(path)
        _verify(path, "monitor.json", sums)
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError) as exc:
            raise DataError(f"{meta_path} is damaged ({str(exc)[:120]}); export the model "
                            "again") from None
        if meta.get("format") not in FORMATS:
            raise DataError(f"{path} is a bundle of format {meta.get('format')!r}; this "
                            f"runtime reads {list(FORMATS)}: export it again with this version")
        sessions = {}
        graphs = meta.get("graphs")
        if not isinstance(graphs, dict) or not graphs:
            raise DataError(f"{meta_path} names no graphs; export the model again")
        for name, file in graphs.items():
            _verify(path, file, sums)
            sessions[name] = _session(path / file, threads)
        return cls(sessions, meta, threads)

    def set_adaptation(self, mode: str, momentum: float | None = None) -> None:
        """Adapt the encoder's batch-norm statistics in ``step`` (``off``, ``always``,
        ``shifted``), as ``SafetyMonitor.set_adaptation``; a bundle without batch norm
        has nothing to adapt."""
        if mode not in ADAPT:
            raise DataError(f"adaptation must be one of {list(ADAPT)}, got {mode!r}")
        if momentum is not None:
            self._momentum = float(momentum)
        self._reset_adaptation()
        self.adapt = mode if "observe" in self.sessions else "off"
        self._lost = False

    # ------------------------------------------------------------------ the onnx backend

    def _feeds(self) -> dict[str, np.ndarray]:
        """The running statistics as the encoder graph's inputs (mean0, var0, mean1, ...)."""
        return {f"{'var' if i % 2 else 'mean'}{i // 2}": t for i, t in enumerate(self._stats)}

    def _encode(self, frames: np.ndarray) -> np.ndarray:
        feeds = self._feeds()
        feeds["frames"] = np.ascontiguousarray(frames, np.float32)
        return self.sessions["encoder"].run(None, feeds)[0]

    def _chances(self, latents: np.ndarray, actions: np.ndarray, memo: np.ndarray
                 ) -> np.ndarray:
        return self.sessions["head"].run(None, {
            "latents": np.ascontiguousarray(latents, np.float32),
            "actions": np.ascontiguousarray(actions, np.float32)})[0]

    def _image_chances(self, images: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return self.sessions["predictor"].run(None, {
            "images": np.ascontiguousarray(images, np.float32),
            "actions": np.ascontiguousarray(actions, np.float32)})[0]

    @property
    def _adapting(self) -> bool:
        return self.adapt != "off"

    def _observe(self, frame: np.ndarray) -> None:
        self._buffer.append(frame)
        if len(self._buffer) < self._batch:
            return
        frames, self._buffer = np.stack(self._buffer), []  # spent, whatever the graph does
        batch = self.sessions["observe"].run(None, {"frames": frames})
        m = np.float32(self._momentum)
        self._stats = [(1 - m) * s + m * b for s, b in zip(self._stats, batch, strict=True)]
        self._frames_seen += len(frames)

    def _adapted_frames(self) -> int:
        return self._frames_seen

    def _update_due(self) -> bool:
        return len(self._buffer) + 1 >= self._batch

    def _adaptation_state(self):
        return [t.copy() for t in self._stats], self._frames_seen, list(self._buffer)

    def _load_adaptation(self, state) -> None:
        self._stats, self._frames_seen, self._buffer = state

    def _reset_adaptation(self) -> None:
        self._stats = [t.copy() for t in self._fitted]
        self._buffer = []
        self._frames_seen = 0
