"""The emotion classifier: one ONNX Runtime CPU session, all faces (and all their TTA views) of a frame in one batch.

Threads are set explicitly (``intra_op_num_threads``, default 2 = the Tiago++ budget; one inter-op thread,
sequential execution) so the classifier never oversubscribes the robot's cores, and its idle workers stop spinning
when a run returns (``spin="run"``), so they do not take the cores from the face detector between frames.
Outputs are returned as probabilities: softmax is applied when the bundle says the model emits logits. A model
exported with a fixed batch of 1 is run face by face.

:meth:`Classifier.classify` is the contract end to end: resized faces (N, h, w) -> ``tta.views`` -> normalise ->
one ``session.run`` over every view -> ``tta.merge`` (mean over the views) -> softmax when the model emits logits.
``__call__`` runs an already-normalised NCHW batch as it is (one view).

At load (:meth:`Classifier.from_bundle`) the manifest is checked against the ONNX session: the input and output
names exist, the input's channels / height / width and the output's width agree with the manifest and its labels,
and one test call on a mid-grey face gives finite scores of the declared kind (``probabilities`` must be
non-negative and sum to 1 per face). Every mismatch is listed in one :class:`ClassifierError`.
"""

from __future__ import annotations

import logging
import os
from typing import Any, List, Optional, Sequence

import numpy as np

from ferry_robot import onnxfile
from ferry_robot import tta as tta_mod

log = logging.getLogger(__name__)


class ClassifierError(ValueError):
    """The model cannot be run as the bundle describes (names what was observed and what was expected)."""


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS has one): the most threads worth asking for."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def softmax(x: np.ndarray) -> np.ndarray:
    z = x - x.max(axis=1, keepdims=True)
    e = np.exp(z)
    return (e / e.sum(axis=1, keepdims=True)).astype(np.float32)


# What ONNX Runtime's idle intra-op workers do (session config entries): "on" spin between and after runs (its
# default); "run" spin while a run lasts and stop when it returns, so the detector and the overlay have the cores
# (the runtime's default: on 2 AVX2 cores the whole frame's p95 0.81-0.94x of "on", the classifier's own time
# unchanged; BENCHMARKS.md, "ONNX Runtime's idle workers"); "off" never spin (every parallel section wakes sleeping
# workers: up to 1.4x the face p95). benchmarks/bench_ort_threads.py measures them.
SPIN_OPTIONS = {"on": (), "run": (("session.force_spinning_stop", "1"),),
                "off": (("session.intra_op.allow_spinning", "0"),)}
DEFAULT_SPIN = "run"
MAX_MODEL_BYTES = 512 << 20  # the robot allows ~150 MB of model files in all


class Classifier:
    def __init__(self, model_path: str, labels: Sequence[str], output_kind: str = "logits", threads: int = 2,
                 input_name: Optional[str] = None, output_name: Optional[str] = None, preprocess: Any = None,
                 tta: str = "none", spin: str = DEFAULT_SPIN) -> None:
        import onnxruntime as ort  # imported here so that importing ferry_robot stays cheap

        if output_kind not in ("logits", "probabilities"):
            raise ClassifierError("output kind must be 'logits' or 'probabilities', got {!r}".format(output_kind))
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ClassifierError("threads must be an integer >= 1, got {!r}".format(threads))
        try:
            tta_mod.check_mode(tta)
        except tta_mod.TTAError as e:
            raise ClassifierError(str(e))
        if spin not in SPIN_OPTIONS:
            raise ClassifierError("spin must be one of {}, got {!r}".format(list(SPIN_OPTIONS), spin))
        if not os.path.isfile(str(model_path)):
            raise ClassifierError("model file {} does not exist".format(model_path))
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        for key, value in SPIN_OPTIONS[spin]:
            so.add_session_config_entry(key, value)
        size = os.path.getsize(str(model_path))
        if size > MAX_MODEL_BYTES:
            raise ClassifierError("{}: {} bytes, more than the robot's model budget allows (limit {})".format(
                model_path, size, MAX_MODEL_BYTES))
        with open(str(model_path), "rb") as f:
            blob = f.read(MAX_MODEL_BYTES + 1)
        try:
            external = onnxfile.external_tensors(blob)
        except onnxfile.NotONNX as e:
            raise ClassifierError("{}: cannot load it as an ONNX model (not a well-formed ONNX file: {}); re-export "
                                  "the model or re-write the bundle".format(model_path, e))
        if external:
            raise ClassifierError("{}: tensor(s) {} keep their data in ONNX external data files, which no sha256 "
                                  "of the bundle covers; re-export the model as one self-contained file".format(
                                      model_path, external[:5]))
        try:
            # from the bytes, not the path: what runs is exactly what was read (and hashed by the bundle reader),
            # and a model whose tensors live in external data files, which no sha256 covers, cannot load at all
            self.session = ort.InferenceSession(blob, sess_options=so, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own pybind exception types (InvalidProtobuf, Fail, ...)
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            if "external" in first.lower():
                raise ClassifierError("{}: its tensors are in ONNX external data files, which a bundle does not "
                                      "carry; re-export the model as one self-contained file ({})".format(
                                          model_path, first[:200]))
            raise ClassifierError("{}: onnxruntime cannot load it as an ONNX model ({}); re-export the model or "
                                  "re-write the bundle".format(model_path, first[:300]))
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        self.model_path = str(model_path)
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
        self.output_shape = list(next(o.shape for o in outputs if o.name == self.output_name))
        self.fixed_batch = isinstance(shape[0], int) and shape[0] > 0
        self.labels = tuple(labels)
        self.output_kind = output_kind
        self.threads = int(threads)
        self.spin = spin
        self.preprocess = preprocess
        self.tta = tta

    @classmethod
    def from_bundle(cls, bundle: Any, threads: int = 2, tta: Optional[str] = None, check: bool = True
                    ) -> "Classifier":
        """The bundle's classifier (its TTA unless ``tta`` overrides it), checked against the manifest."""
        clf = cls(str(bundle.model_path), bundle.labels, bundle.output_kind, threads=threads,
                  input_name=bundle.input_name, output_name=bundle.output_name, preprocess=bundle.preprocess,
                  tta=bundle.tta if tta is None else tta)
        if check:
            clf.check(bundle.manifest["input"].get("shape"))
        return clf

    # ------------------------------------------------------------------ the load-time check
    def check(self, manifest_shape: Optional[List[int]] = None) -> None:
        """Raise ClassifierError listing every disagreement between the manifest and the model (see module doc)."""
        errors = []
        want = list(manifest_shape) if manifest_shape else None
        if len(self.input_shape) != 4:
            errors.append("model input {!r} has shape {}, the manifest describes NCHW {}".format(
                self.input_name, self.input_shape, want))
        elif want is not None:
            for axis, name in ((1, "channels"), (2, "height"), (3, "width")):
                d = self.input_shape[axis]
                if isinstance(d, int) and d > 0 and d != want[axis]:
                    errors.append("model input {} is {}, the manifest's input.shape says {} (fix input.size/color "
                                  "or re-export at that size)".format(name, d, want[axis]))
        k = self.output_shape[-1] if self.output_shape else None
        if isinstance(k, int) and k > 0 and k != len(self.labels):
            errors.append("model output {!r} has {} scores per face, the manifest has {} labels".format(
                self.output_name, k, len(self.labels)))
        if not errors and self.preprocess is not None:
            h, w = self.preprocess.size
            try:
                out = self._run(self.preprocess.normalize(np.full((1, h, w), 128, np.uint8)))
            except Exception as e:  # onnxruntime's own exception types
                errors.append("a test call on one {}x{} face failed: {}".format(
                    h, w, str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__))
            else:
                if out.shape[1] != len(self.labels):
                    errors.append("a test call gives {} scores per face, the manifest has {} labels".format(
                        out.shape[1], len(self.labels)))
                elif not np.all(np.isfinite(out)):
                    errors.append("a test call gives non-finite scores {}".format(out[0].tolist()))
                elif self.output_kind == "probabilities" and (out.min() < -1e-4 or abs(out.sum() - 1.0) > 1e-3):
                    errors.append("output.kind is 'probabilities' but a test call gives scores {} (min {:.4g}, sum "
                                  "{:.4g}); set output.kind to 'logits' if the model emits logits".format(
                                      np.round(out[0], 4).tolist(), float(out.min()), float(out.sum())))
        if errors:
            raise ClassifierError("{}: the manifest does not match the model: {}".format(self.model_path,
                                                                                       "; ".join(errors)))

    # ------------------------------------------------------------------ running
    def _check(self, batch: np.ndarray) -> None:
        want = self.input_shape
        if batch.ndim != len(want) or any(isinstance(d, int) and d > 0 and d != b
                                          for d, b in zip(want[1:], batch.shape[1:])):
            raise ClassifierError("batch shape {} does not fit the model input {} (check the manifest's input "
                                  "block against the model)".format(list(batch.shape), want))

    def _run(self, batch: np.ndarray) -> np.ndarray:
        """Normalised NCHW batch -> raw model outputs (N, K) float32 (no softmax)."""
        batch = np.ascontiguousarray(batch, dtype=np.float32)
        self._check(batch)
        if self.fixed_batch and batch.shape[0] != self.input_shape[0]:
            out = np.concatenate([self.session.run([self.output_name], {self.input_name: batch[i:i + 1]})[0]
                                  for i in range(batch.shape[0])])
        else:
            out = self.session.run([self.output_name], {self.input_name: batch})[0]
        return np.asarray(out, dtype=np.float32).reshape(batch.shape[0], -1)

    def _finish(self, out: np.ndarray) -> np.ndarray:
        if out.shape[1] != len(self.labels):
            raise ClassifierError("model emits {} scores per face but the bundle has {} labels".format(
                out.shape[1], len(self.labels)))
        return softmax(out) if self.output_kind == "logits" else out.astype(np.float32)

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        """float32 NCHW batch (already normalised, one view) -> probabilities (N, len(labels)) float32."""
        batch = np.asarray(batch, dtype=np.float32)
        if batch.shape[0] == 0:
            return np.zeros((0, len(self.labels)), np.float32)
        return self._finish(self._run(batch))

    def classify(self, pixels: np.ndarray) -> np.ndarray:
        """Resized faces (N, h, w) uint8 -> probabilities (N, len(labels)): views, one batch, merge, softmax."""
        if self.preprocess is None:
            raise ClassifierError("classify() needs the preprocessing contract: build the classifier with "
                                  "Classifier.from_bundle(bundle) or pass preprocess=")
        pixels = np.asarray(pixels)
        if pixels.ndim != 3:
            raise ClassifierError("classify expects resized faces (N, h, w), got shape {}".format(pixels.shape))
        if pixels.shape[0] == 0:
            return np.zeros((0, len(self.labels)), np.float32)
        n_views = tta_mod.N_VIEWS[self.tta]
        v = tta_mod.views(pixels, self.tta)  # as evaluation and the teacher cache make them
        out = self._run(self.preprocess.normalize(v.reshape((-1,) + v.shape[2:])))
        return self._finish(tta_mod.merge(out, n_views) if n_views > 1 else out)
