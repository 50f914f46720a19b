"""One actor step for one UAV, with its LSTM state, on TorchScript or ONNX Runtime.

The runtime calls `step(obs)` once per decision with obs (1, 1, D) float32 and gets the logits
(A,) back; the backend keeps (h, c). ONNX Runtime comes with the `runtime` extra and
needs an artifact exported with `--onnx`; "auto" takes it when both are there.
"""

from __future__ import annotations

import numpy as np

from .artifact import PolicyArtifact

BACKENDS = ("auto", "torchscript", "onnxruntime")
"""Actor backends; torch loads only when the TorchScript one runs."""


class TorchScriptStep:
    name = "torchscript"

    def __init__(self, artifact: PolicyArtifact):
        self.artifact = artifact
        self.reset()

    def reset(self) -> None:
        self.h, self.c = self.artifact.initial_state(1)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        import torch  # only a TorchScript runtime loads torch
        with torch.inference_mode():
            logits, self.h, self.c = self.artifact.module(torch.from_numpy(obs), self.h, self.c)
        return logits[0, 0].numpy()

    def state_norm(self) -> float:
        return float(self.h.abs().sum() + self.c.abs().sum())


class OnnxStep:
    name = "onnxruntime"

    def __init__(self, artifact: PolicyArtifact, graph: bytes):
        import onnxruntime as ort
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1      # one UAV, one decision at a time: no thread pool
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        self.session = ort.InferenceSession(graph, opts, providers=["CPUExecutionProvider"])
        self.size = artifact.lstm_hidden or 1
        self.reset()

    def reset(self) -> None:
        self.h = np.zeros((1, 1, self.size), dtype=np.float32)
        self.c = np.zeros((1, 1, self.size), dtype=np.float32)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        logits, self.h, self.c = self.session.run(None, {"obs": obs, "h": self.h, "c": self.c})
        return logits[0, 0]

    def state_norm(self) -> float:
        return float(np.abs(self.h).sum() + np.abs(self.c).sum())


def onnxruntime_available() -> bool:
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def make_step(artifact: PolicyArtifact, agent: int, backend: str = "auto"):
    if backend not in BACKENDS:
        raise ValueError(f"backend = {backend!r}: choose from {', '.join(BACKENDS)}")
    graph = artifact.onnx_graph(agent)
    if backend == "onnxruntime":
        if graph is None:
            raise ValueError(f"{artifact.path} has no ONNX actor (export it with --onnx)")
        if not onnxruntime_available():
            raise ValueError("backend onnxruntime: the onnxruntime package is not installed (pip install lbdsil[runtime])")
        return OnnxStep(artifact, graph)
    if backend == "auto" and graph is not None and onnxruntime_available():
        return OnnxStep(artifact, graph)
    return TorchScriptStep(artifact)
