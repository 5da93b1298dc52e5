"""The emotion classifier: one ONNX Runtime CPU session, all faces of a frame in one batch.

Threads are set explicitly (``intra_op_num_threads``, default 2 = the Tiago++ budget; one inter-op thread,
sequential execution) so the classifier never oversubscribes the robot's cores. Outputs are returned as
probabilities: softmax is applied when the bundle says the model emits logits. A model exported with a fixed batch
of 1 is run face by face.
"""

from __future__ import annotations

import logging
import os
from typing import Any, Optional, Sequence

import numpy as np

log = logging.getLogger(__name__)


class ClassifierError(ValueError):
    """The model cannot be run as the bundle describes (names what was observed and what was expected)."""


def softmax(x: np.ndarray) -> np.ndarray:
    z = x - x.max(axis=1, keepdims=True)
    e = np.exp(z)
    return (e / e.sum(axis=1, keepdims=True)).astype(np.float32)


class Classifier:
    def __init__(self, model_path: str, labels: Sequence[str], output_kind: str = "logits", threads: int = 2,
                 input_name: Optional[str] = None, output_name: Optional[str] = None) -> None:
        import onnxruntime as ort  # imported here so that importing ferry_robot stays cheap

        if output_kind not in ("logits", "probabilities"):
            raise ClassifierError("output kind must be 'logits' or 'probabilities', got {!r}".format(output_kind))
        if threads < 1:
            raise ClassifierError("threads must be >= 1, got {}".format(threads))
        if not os.path.isfile(str(model_path)):
            raise ClassifierError("model file {} does not exist".format(model_path))
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        self.session = ort.InferenceSession(str(model_path), sess_options=so, providers=["CPUExecutionProvider"])
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        self.input_name = input_name or inputs[0].name
        self.output_name = output_name or outputs[0].name
        names_in, names_out = [i.name for i in inputs], [o.name for o in outputs]
        errors = []
        if self.input_name not in names_in:
            errors.append("input {!r} not in the model's inputs {}".format(self.input_name, names_in))
        if self.output_name not in names_out:
            errors.append("output {!r} not in the model's outputs {}".format(self.output_name, names_out))
        if errors:
            raise ClassifierError("{}: {}".format(model_path, "; ".join(errors)))
        shape = next(i.shape for i in inputs if i.name == self.input_name)
        self.input_shape = list(shape)
        self.fixed_batch = isinstance(shape[0], int) and shape[0] > 0
        self.labels = tuple(labels)
        self.output_kind = output_kind
        self.threads = int(threads)

    @classmethod
    def from_bundle(cls, bundle: Any, threads: int = 2) -> "Classifier":
        return cls(str(bundle.model_path), bundle.labels, bundle.output_kind, threads=threads,
                   input_name=bundle.input_name, output_name=bundle.output_name)

    def _check(self, batch: np.ndarray) -> None:
        want = self.input_shape
        if batch.ndim != len(want) or any(isinstance(d, int) and d > 0 and d != b
                                          for d, b in zip(want[1:], batch.shape[1:])):
            raise ClassifierError("batch shape {} does not fit the model input {} (check the manifest's input "
                                  "block against the model)".format(list(batch.shape), want))

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        """float32 NCHW batch -> probabilities (N, len(labels)) float32."""
        batch = np.ascontiguousarray(batch, dtype=np.float32)
        if batch.shape[0] == 0:
            return np.zeros((0, len(self.labels)), np.float32)
        self._check(batch)
        if self.fixed_batch and batch.shape[0] != self.input_shape[0]:
            out = np.concatenate([self.session.run([self.output_name], {self.input_name: batch[i:i + 1]})[0]
                                  for i in range(batch.shape[0])])
        else:
            out = self.session.run([self.output_name], {self.input_name: batch})[0]
        out = np.asarray(out, dtype=np.float32).reshape(batch.shape[0], -1)
        if out.shape[1] != len(self.labels):
            raise ClassifierError("model emits {} scores per face but the bundle has {} labels".format(
                out.shape[1], len(self.labels)))
        return softmax(out) if self.output_kind == "logits" else out
