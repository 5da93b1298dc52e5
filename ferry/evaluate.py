"""Evaluate a model artifact on every image under ``DIR/test/`` of a Kaggle-layout folder.

``python -m ferry.evaluate ARTIFACT --data DIR`` where ARTIFACT is a ferry checkpoint (``.safetensors``), an ONNX
artifact (``.onnx`` with its ``.artifact.json``) or a release bundle folder (``manifest.json`` + ``model.onnx``).
The last stdout line is one JSON object: n, accuracy, ci98_low/high (Wilson, z = 2.33), ci95_low/high, the
normal-approximation CIs, per_class_recall, macro_f1, confusion (rows = true class).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np

from ferry.data import load_folder, resolve_data_dir
from ferry_robot import LABELS
from ferry_robot.preprocess import Preprocess
from profiles import stats

log = logging.getLogger(__name__)


class Predictor(Protocol):
    preprocess: Preprocess
    labels: tuple[str, ...]

    def predict_logits(self, crops: Sequence[np.ndarray] | np.ndarray) -> np.ndarray: ...


class TorchPredictor:
    def __init__(self, path: Path):
        from models.checkpoint import load_model

        self.model, self.card = load_model(path)
        self.preprocess = Preprocess.from_dict(self.card["preprocessing"])
        self.labels = tuple(self.card.get("labels", LABELS))

    def predict_logits(self, crops: Sequence[np.ndarray] | np.ndarray, batch_size: int = 256) -> np.ndarray:
        import torch

        out = []
        with torch.no_grad():
            for i in range(0, len(crops), batch_size):
                x = torch.from_numpy(self.preprocess(list(crops[i:i + batch_size])))
                out.append(self.model(x).float().numpy())
        return np.concatenate(out) if out else np.zeros((0, len(self.labels)), np.float32)


class OnnxPredictor:
    def __init__(self, model_path: Path, preprocess: Preprocess, labels: Sequence[str], threads: int = 2,
                 output_kind: str = "logits"):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(model_path), so, providers=["CPUExecutionProvider"])
        self.input_name = self.session.get_inputs()[0].name
        self.preprocess = preprocess
        self.labels = tuple(labels)
        self.output_kind = output_kind

    def predict_logits(self, crops: Sequence[np.ndarray] | np.ndarray, batch_size: int = 256) -> np.ndarray:
        """Scores per class (logits, or probabilities for a model whose output kind is probabilities)."""
        out = []
        for i in range(0, len(crops), batch_size):
            x = self.preprocess(list(crops[i:i + batch_size]))
            out.append(self.session.run(None, {self.input_name: x})[0])
        return np.concatenate(out) if out else np.zeros((0, len(self.labels)), np.float32)


def load_predictor(path: str | Path, threads: int = 2) -> Predictor:
    """A predictor for a checkpoint, an ONNX artifact or a release bundle folder."""
    path = Path(path)
    if path.is_dir():
        from ferry_robot.bundle import load_bundle

        b = load_bundle(str(path))
        return OnnxPredictor(Path(b.model_path), b.preprocess, b.labels, threads, b.output_kind)
    if path.name.endswith(".artifact.json"):
        path = path.with_name(path.name[: -len(".artifact.json")])
    if path.suffix == ".onnx":
        from models.artifact import Artifact

        art = Artifact.load(path)
        return OnnxPredictor(path, Preprocess.from_dict(art.preprocessing),
                             art.config.get("labels", LABELS) if isinstance(art.config, dict) else LABELS, threads)
    if path.suffix in (".safetensors", ".pth", ".pt"):
        return TorchPredictor(path)
    raise ValueError(f"{path}: not an artifact ferry can evaluate (expected .safetensors, .onnx or a bundle folder)")


def summarize(y_true: np.ndarray, y_pred: np.ndarray, labels: Sequence[str] = LABELS) -> dict:
    cm = stats.confusion_matrix(y_true, y_pred, len(labels))
    out = stats.accuracy_summary(y_true == y_pred)
    out["per_class_recall"] = {name: float(r) for name, r in zip(labels, stats.per_class_recall(cm))}
    out["macro_f1"] = stats.macro_f1(cm)
    out["confusion"] = cm.tolist()
    out["labels"] = list(labels)
    return out


def evaluate(artifact: str | Path, data_dir: str | Path, threads: int = 2) -> dict:
    """Accuracy of ``artifact`` on every image under ``data_dir/test/``, whatever its file-name prefix."""
    data = load_folder(data_dir, subdirs=("test",))
    pred = load_predictor(artifact, threads)
    if tuple(pred.labels) != tuple(LABELS):
        raise ValueError(f"{artifact}: label order {pred.labels} differs from FER2013's {LABELS}")
    scores = pred.predict_logits(data.images)
    out = summarize(data.labels, scores.argmax(1))
    out["artifact"] = str(artifact)
    out["data"] = str(data_dir)
    out["data_hash"] = data.content_hash
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ferry-evaluate", description=__doc__.splitlines()[0])
    ap.add_argument("artifact", help="checkpoint .safetensors, ONNX artifact or release bundle folder")
    ap.add_argument("--data", help="Kaggle-layout folder with test/<class>/*.jpg (default: $FER2013_DIR)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    data = resolve_data_dir(args.data)
    if data is None:
        ap.error("no dataset: pass --data DIR or set FER2013_DIR")
    r = evaluate(args.artifact, data, args.threads)
    log.info("evaluate: %s on %s: accuracy %.4f [98%% CI %.4f, %.4f] n=%d", args.artifact, data, r["accuracy"],
             r["ci98_low"], r["ci98_high"], r["n"])
    print(json.dumps(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
