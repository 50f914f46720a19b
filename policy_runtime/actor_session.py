"""The one place an exported actor is opened: an ONNX Runtime session or a TorchScript module, and
the choice between them.

`backend` is "auto" (ONNX Runtime when the artifact has an ONNX member and onnxruntime is
installed, else TorchScript), "onnxruntime" or "torchscript". torch is imported only when a
TorchScript actor is opened, so a runtime flying ONNX never loads it.
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path

BACKENDS = ("auto", "torchscript", "onnxruntime")
"""Actor backends; torch loads only when the TorchScript one runs."""


def onnxruntime_available() -> bool:
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def choose_backend(backend: str, has_onnx: bool, what: str | Path) -> str:
    """ "onnxruntime" or "torchscript" for the requested `backend`; ValueError names what is missing."""
    if backend not in BACKENDS:
        raise ValueError(f"backend = {backend!r}: choose from {', '.join(BACKENDS)}")
    if backend == "onnxruntime":
        if not has_onnx:
            raise ValueError(f"{what} has no ONNX actor (export it with --onnx)")
        if not onnxruntime_available():
            raise ValueError("backend onnxruntime: the onnxruntime package is not installed (pip install lbdsil[runtime])")
        return "onnxruntime"
    if backend == "auto" and has_onnx and onnxruntime_available():
        return "onnxruntime"
    return "torchscript"


def onnx_session(graph: bytes, threads: int | None = 1, sequential: bool = False):
    """An ONNX Runtime session on the CPU. `threads` = 1: one decision at a time on a companion
    computer, no thread pool; None: ONNX Runtime's own choice (evaluation and export checks)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads is not None:
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = threads
    if sequential:
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(graph, opts, providers=["CPUExecutionProvider"])


def load_torchscript(data: bytes, path: str | Path):
    """The TorchScript module in `data` (on the CPU, in eval mode); ValueError for a corrupt one."""
    import torch

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(io.BytesIO(data), map_location="cpu")
    except Exception as exc:  # torch raises several kinds on a corrupt archive
        raise ValueError(f"{path}: actor.pt is not a loadable TorchScript module ({type(exc).__name__})") from None
    return module.eval()
