"""Evaluate a model artifact (or an ensemble of them) on FER2013's test split, with or without test-time augmentation.

``python -m profiles.evaluate ARTIFACT [ARTIFACT ...] --data DIR|CSV [--tta none,flip,tencrop] [--weights 0.6,0.4]``

ARTIFACT is a ferry checkpoint (``.safetensors``; checked against its ``.artifact.json`` when one is beside it), an
ONNX artifact (``.onnx`` with its ``.artifact.json``) or a release bundle folder (``manifest.json`` + ``model.onnx``).
Data: a Kaggle-layout folder (every image under ``test/``, whatever its file-name prefix) or the Kaggle CSV (its
``PublicTest`` rows). Several artifacts are evaluated as an ensemble: the weighted mean of their softmax
probabilities (each model under the same TTA), reported as log-probabilities. TTA views and their merge are the
robot's own (``ferry_robot.tta``). The last stdout line is one JSON object for the first TTA mode: n, accuracy,
ci98_low/high (Wilson, z = 2.33), ci95_low/high, normal-approximation CIs, per_class_recall, macro_f1, confusion
(rows = true class), and ``by_tta`` with the headline figures of every mode asked for.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np

from ferry.data import DataError, load_csv, load_folder, resolve_data_dir
from ferry_robot import LABELS
from ferry_robot import tta as tta_mod
from ferry_robot.preprocess import ContractError, Preprocess
from ferry import stats

log = logging.getLogger(__name__)


class EvaluateError(ValueError):
    """An artifact or data set cannot be evaluated (names the input and the fix)."""


class Predictor(Protocol):
    preprocess: Preprocess
    labels: tuple[str, ...]

    def scores(self, x: np.ndarray) -> np.ndarray:
        """Model input batch (N, C, h, w) float32 -> (N, K) logits (or probabilities, see ``output_kind``)."""
        ...


class _Base:
    preprocess: Preprocess

    def predict_logits(self, crops: Sequence[np.ndarray] | np.ndarray, batch_size: int = 256) -> np.ndarray:
        """Outputs on face crops of any size, no TTA."""
        return predict(self, crops, "none", batch_size)  # type: ignore[arg-type]


class TorchPredictor(_Base):
    output_kind = "logits"

    def __init__(self, path: Path):
        from models.checkpoint import load_model

        self.model, self.card = load_model(path)
        self.preprocess = Preprocess.from_dict(self.card["preprocessing"])
        self.labels = tuple(self.card.get("labels", LABELS))

    def scores(self, x: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            return self.model(torch.from_numpy(np.ascontiguousarray(x))).float().numpy()


class OnnxPredictor(_Base):
    def __init__(self, model_path: Path, preprocess: Preprocess, labels: Sequence[str] | None, threads: int = 2,
                 output_kind: str = "logits"):
        from ferry.ort import session

        self.session = session(model_path, threads)
        self.input_name = self.session.get_inputs()[0].name
        self.preprocess = preprocess
        meta = self.session.get_modelmeta().custom_metadata_map
        self.labels = tuple(json.loads(meta["labels"])) if labels is None and "labels" in meta else \
            tuple(labels if labels is not None else LABELS)
        self.output_kind = output_kind

    def scores(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(self.session.run(None, {self.input_name: x})[0], np.float32)


def predict(pred: Predictor, crops: Sequence[np.ndarray] | np.ndarray, tta: str = "none",
            batch_size: int = 256) -> np.ndarray:
    """Merged (N, K) outputs of ``pred`` on face crops under a TTA mode (resize -> views -> normalise -> merge)."""
    tta_mod.check_mode(tta)
    pre = pred.preprocess
    n_views = tta_mod.N_VIEWS[tta]
    out = []
    for i in range(0, len(crops), batch_size):
        pixels = np.stack([pre.resize(c) for c in crops[i:i + batch_size]])
        views = tta_mod.views(pixels, tta)  # (V, n, h, w)
        x = pre.normalize(views.reshape(-1, *views.shape[2:]))
        out.append(tta_mod.merge(pred.scores(x), n_views))
    return np.concatenate(out) if out else np.zeros((0, len(pred.labels)), np.float32)


def log_softmax(x: np.ndarray) -> np.ndarray:
    z = x - x.max(axis=1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=1, keepdims=True))


def ensemble_scores(preds: Sequence[Predictor], crops: Sequence[np.ndarray] | np.ndarray, tta: str = "none",
                    weights: Sequence[float] | None = None) -> np.ndarray:
    """One model: its merged outputs. Several: log of the weighted mean of their softmax probabilities."""
    if len(preds) == 1:
        return predict(preds[0], crops, tta)
    w = np.asarray(weights if weights is not None else [1.0] * len(preds), np.float64)
    w = w / w.sum()
    probs = None
    for p, wi in zip(preds, w):
        s = predict(p, crops, tta)
        pr = np.exp(log_softmax(s)) if getattr(p, "output_kind", "logits") == "logits" else s
        probs = wi * pr if probs is None else probs + wi * pr
    return np.log(np.clip(probs, 1e-12, None)).astype(np.float32)


def _verify_checkpoint(path: Path) -> None:
    """A checkpoint with an ``.artifact.json`` beside it must match the sha256 recorded there."""
    from models.artifact import Artifact, ArtifactError, record_path_for

    if record_path_for(path).exists():
        try:
            Artifact.load(path, verify=True)
        except ArtifactError as e:
            raise EvaluateError(f"{path}: does not match its record {record_path_for(path).name} ({e}); the file "
                                f"was changed or corrupted — restore it or re-run the stage that wrote it") from e


def load_predictor(path: str | Path, threads: int = 2) -> Predictor:
    """A predictor for a checkpoint, an ONNX artifact or a release bundle folder."""
    path = Path(path)
    if not path.exists():
        raise EvaluateError(f"{path}: no such file or folder (a .safetensors checkpoint, an .onnx artifact or a "
                            f"release bundle folder)")
    if path.is_dir():
        from ferry_robot.bundle import load_bundle

        b = load_bundle(str(path))
        pred = OnnxPredictor(Path(b.model_path), b.preprocess, b.labels, threads, b.output_kind)
        pred.tta = b.tta  # the release's own TTA: what "--tta auto" evaluates
        return pred
    if path.name.endswith(".artifact.json"):
        path = path.with_name(path.name[: -len(".artifact.json")])
    if path.suffix == ".onnx":
        from models.artifact import Artifact

        art = Artifact.load(path)
        return OnnxPredictor(path, Preprocess.from_dict(art.preprocessing), art.labels, threads)
    if path.suffix == ".safetensors":
        _verify_checkpoint(path)
        return TorchPredictor(path)
    if path.suffix in (".pth", ".pt", ".bin"):
        raise EvaluateError(f"{path}: a {path.suffix} file holds weights without ferry's card (architecture, "
                            f"preprocessing, labels), so it cannot be evaluated as it is; train or fine-tune from it "
                            f"with a teacher recipe (model.pretrained = \"{path}\") and evaluate the checkpoint that "
                            f"writes")
    raise EvaluateError(f"{path}: not an artifact ferry can evaluate (expected .safetensors, .onnx or a bundle folder)")


def load_test_split(data: str | Path):
    """FER2013's test faces: every image under ``DIR/test/`` of a folder, or the PublicTest rows of the CSV."""
    p = Path(data)
    if p.is_file() and p.suffix.lower() == ".csv":
        return load_csv(p).split("PublicTest")
    if p.is_dir():
        if not (p / "test").is_dir():
            raise EvaluateError(f"{p}: has no test/ folder (expected test/<class>/*.jpg); pass the FER2013 folder "
                                f"or the Kaggle fer2013.csv")
        return load_folder(p, subdirs=("test",))
    raise EvaluateError(f"{p}: neither a FER2013 folder nor a .csv file")


def evaluate(artifacts: str | Path | Sequence[str | Path], data_dir: str | Path, threads: int = 2,
             tta: str | Sequence[str] = "none", weights: Sequence[float] | None = None) -> dict:
    """Accuracy of ``artifacts`` (one, or an ensemble) on the test split under each TTA mode in ``tta``."""
    arts = [artifacts] if isinstance(artifacts, (str, Path)) else list(artifacts)
    modes = [tta] if isinstance(tta, str) else list(tta)
    for m in modes:
        if m != "auto":
            tta_mod.check_mode(m)
    if weights is not None and len(weights) != len(arts):
        raise EvaluateError(f"--weights has {len(weights)} values for {len(arts)} artifacts")
    data = load_test_split(data_dir)
    preds = [load_predictor(a, threads) for a in arts]
    own = getattr(preds[0], "tta", "none")  # "auto": a release bundle's own TTA, else none
    modes = list(dict.fromkeys(own if m == "auto" else m for m in modes))
    for a, p in zip(arts, preds):
        if tuple(p.labels) != tuple(LABELS):
            raise EvaluateError(f"{a}: label order {p.labels} differs from FER2013's {LABELS}")
    by_tta, first = {}, None
    for m in modes:
        scores = ensemble_scores(preds, data.images, m, weights)
        r = stats.classification_summary(data.labels, scores.argmax(1), LABELS)
        by_tta[m] = {k: r[k] for k in ("n", "accuracy", "ci98_low", "ci98_high", "macro_f1")}
        if first is None:
            first = r
            first["tta"] = m
            first["_scores"] = scores
    out = {k: v for k, v in first.items() if k != "_scores"}
    out.update(artifact=str(arts[0]) if len(arts) == 1 else [str(a) for a in arts], data=str(data_dir),
               data_hash=data.content_hash, by_tta=by_tta, tta_merge=tta_mod.MERGE)
    if len(arts) > 1:
        w = np.asarray(weights if weights is not None else [1.0] * len(arts), np.float64)
        out["ensemble"] = {"members": [str(a) for a in arts], "weights": (w / w.sum()).tolist(),
                           "merge": "log of the weighted mean of the members' softmax probabilities"}
    return out


def _floats(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if any(v < 0 for v in vals) or not sum(vals) > 0:
        raise argparse.ArgumentTypeError(f"weights must be >= 0 with a positive sum, got {text!r}")
    return vals


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ferry-evaluate", description=__doc__.splitlines()[0])
    ap.add_argument("artifact", nargs="+", help="checkpoint .safetensors, ONNX artifact or release bundle folder; "
                                                "several = an ensemble")
    ap.add_argument("--data", help="FER2013 folder with test/<class>/*.jpg or the Kaggle CSV (default: $FER2013_DIR)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--tta", default="auto", help=f"comma-separated TTA modes from {list(tta_mod.MODES)} or 'auto' "
                                                  f"(a release bundle's own, else none); the first is the headline, "
                                                  f"every one is in by_tta (default auto)")
    ap.add_argument("--weights", type=_floats, help="ensemble weights, comma-separated (default: equal)")
    args = ap.parse_args(argv)
    from ferry.config import setup_logging

    setup_logging()
    if args.threads < 1:
        ap.error(f"--threads must be >= 1, got {args.threads}")
    modes = [m.strip() for m in args.tta.split(",") if m.strip()]
    bad = [m for m in modes if m not in tta_mod.MODES and m != "auto"]
    if bad or not modes:
        ap.error(f"--tta: unknown mode(s) {bad or [args.tta]}; choose from {list(tta_mod.MODES)}")
    data = resolve_data_dir(args.data)
    if data is None:
        ap.error("no dataset: pass --data DIR (or the Kaggle CSV) or set FER2013_DIR")
    try:
        r = evaluate(args.artifact, data, args.threads, modes, args.weights)
    except (EvaluateError, DataError, ContractError, ValueError, OSError) as e:
        print(f"ferry-evaluate: error: {e}", file=sys.stderr)
        return 2
    for m, s in r["by_tta"].items():
        log.info("evaluate: %s on %s, tta=%s: accuracy %.4f [98%% CI %.4f, %.4f] n=%d", r["artifact"], data, m,
                 s["accuracy"], s["ci98_low"], s["ci98_high"], s["n"])
    print(json.dumps(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
