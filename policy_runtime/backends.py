"""One actor step for one UAV, with its LSTM state, on TorchScript or ONNX Runtime.

The runtime calls `step(obs)` once per decision with obs (1, 1, D) float32 and gets the logits
(A,) back; the backend keeps (h, c). ONNX Runtime comes with the `runtime` extra and
needs an artifact exported with `--onnx`; "auto" takes it when both are there.
"""

from __future__ import annotations

import numpy as np

from .actor_session import BACKENDS, choose_backend, onnx_session, onnxruntime_available
from .artifact import PolicyArtifact

__all__ = ["BACKENDS", "OnnxStep", "TorchScriptStep", "make_step", "onnxruntime_available"]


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
        self.session = onnx_session(graph, threads=1, sequential=True)  # one UAV, one decision at a time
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


def make_step(artifact: PolicyArtifact, agent: int, backend: str = "auto"):
    graph = artifact.onnx_graph(agent)
    if choose_backend(backend, graph is not None, artifact.path) == "onnxruntime" and graph is not None:
        return OnnxStep(artifact, graph)
    return TorchScriptStep(artifact)
