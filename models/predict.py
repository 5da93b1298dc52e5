"""The one way ferry runs a model on faces: a torch model (a checkpoint, or the module a stage holds), an ONNX artifact
or a release bundle, through the robot's contract (``ferry_robot.preprocess``: resize → ``ferry_robot.tta`` views →
normalise → merge). Evaluation, the export and quantization parity checks, the profile's measurement and training's
validation all call it, so "what the robot would score" has one definition.

``predict(pred, crops, tta)`` takes uint8 face crops of any size; ``Predictor.batch_scores(x)`` takes model inputs
that are already normalised (the parity checks compare two runtimes on the same tensor). ``load_predictor(path)``
opens any of the three artifact kinds. torch is imported only by :class:`TorchPredictor`, so measuring an ONNX graph
never loads it (the profile's peak memory would count it).
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ferry_robot import LABELS
from ferry_robot import tta as tta_mod
from ferry_robot.preprocess import Preprocess


class PredictError(ValueError):
    """A path is not an artifact ferry can run, or it does not match its record (names the input and the fix)."""


class Predictor:
    """A model behind the contract: ``scores`` maps a normalised batch (N, C, h, w) float32 to (N, K) outputs,
    logits unless ``output_kind`` says probabilities. ``tta`` is the artifact's own TTA (a bundle's), else none."""

    preprocess: Preprocess
    labels: tuple[str, ...]
    output_kind: str = "logits"
    model_file: Path | None = None
    tta: str = "none"

    def scores(self, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def batch_scores(self, x: np.ndarray, batch_size: int = 256) -> np.ndarray:
        """``scores`` over a normalised batch of any length, ``batch_size`` inputs at a time."""
        out = [self.scores(x[i:i + batch_size]) for i in range(0, len(x), batch_size)]
        return np.concatenate(out) if out else np.zeros((0, len(self.labels)), np.float32)

    @functools.cached_property
    def sha256(self) -> str | None:
        """The model file's sha256 (hashed on first use; it keys the probability cache), None for a model held in
        memory only."""
        from ferry.io import sha256_file

        return sha256_file(self.model_file) if self.model_file is not None else None

    def predict_logits(self, crops: Sequence[np.ndarray] | np.ndarray, batch_size: int = 256) -> np.ndarray:
        """Outputs on face crops of any size, no TTA."""
        return predict(self, crops, "none", batch_size)


class TorchPredictor(Predictor):
    """A torch model on the device its parameters are on (``channels_last``: the memory format training uses)."""

    def __init__(self, model: Any, preprocess: Preprocess, labels: Sequence[str] = LABELS, *,
                 channels_last: bool = False, model_file: str | Path | None = None, card: dict | None = None):
        self.model = model.eval()
        self.preprocess = preprocess
        self.labels = tuple(labels)
        self.channels_last = channels_last
        self.model_file = Path(model_file) if model_file is not None else None
        self.card = card or {}

    @classmethod
    def from_checkpoint(cls, path: str | Path) -> "TorchPredictor":
        from models.checkpoint import load_model

        model, card = load_model(path)
        return cls(model, Preprocess.from_dict(card["preprocessing"]), card.get("labels", LABELS), model_file=path,
                   card=card)

    def scores(self, x: np.ndarray) -> np.ndarray:
        import torch

        device = next(self.model.parameters(), torch.empty(0)).device
        t = torch.from_numpy(np.ascontiguousarray(x)).to(device)
        if self.channels_last:
            t = t.contiguous(memory_format=torch.channels_last)
        with torch.no_grad():
            return self.model(t).float().cpu().numpy()


class OnnxPredictor(Predictor):
    """An ONNX graph under ONNX Runtime (``ferry.ort.session``: ``threads`` intra-op threads), or an open session."""

    def __init__(self, model_path: str | Path, preprocess: Preprocess, labels: Sequence[str] | None = None,
                 threads: int = 2, output_kind: str = "logits", session: Any = None):
        from ferry.ort import session as open_session

        self.model_file = Path(model_path)
        self.session = session if session is not None else open_session(model_path, threads)
        self.input_name = self.session.get_inputs()[0].name
        self.preprocess = preprocess
        meta = self.session.get_modelmeta().custom_metadata_map
        self.labels = tuple(json.loads(meta["labels"])) if labels is None and "labels" in meta else \
            tuple(labels if labels is not None else LABELS)
        self.output_kind = output_kind

    def scores(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(self.session.run(None, {self.input_name: x})[0], np.float32)


def predict(pred: Predictor, crops: Sequence[np.ndarray] | np.ndarray, tta: str = "none",
            batch_size: int = 256, desc: str | None = None) -> np.ndarray:
    """Merged (N, K) outputs of ``pred`` on uint8 face crops under a TTA mode (resize -> views -> normalise ->
    merge, as the robot runs it); ``desc`` shows a progress bar (stderr) under that name."""
    tta_mod.check_mode(tta)
    pre = pred.preprocess
    n_views = tta_mod.N_VIEWS[tta]
    out = []
    starts = range(0, len(crops), batch_size)
    if desc is not None:
        from tqdm import tqdm

        starts = tqdm(starts, desc=desc, unit="batch", leave=False)
    for i in starts:
        pixels = np.stack([pre.resize(c) for c in crops[i:i + batch_size]])
        views = tta_mod.views(pixels, tta)  # (V, n, h, w)
        x = pre.normalize(views.reshape(-1, *views.shape[2:]))
        out.append(tta_mod.merge(pred.scores(x), n_views))
    return np.concatenate(out) if out else np.zeros((0, len(pred.labels)), np.float32)


def _verify_checkpoint(path: Path) -> None:
    """A checkpoint with an ``.artifact.json`` beside it must match the sha256 recorded there."""
    from models.artifact import Artifact, ArtifactError, record_path_for

    if record_path_for(path).exists():
        try:
            Artifact.load(path, verify=True)
        except ArtifactError as e:
            raise PredictError(f"{path}: does not match its record {record_path_for(path).name} ({e}); the file "
                               f"was changed or corrupted — restore it or re-run the stage that wrote it") from e


def load_predictor(path: str | Path, threads: int = 2) -> Predictor:
    """A predictor for a checkpoint (``.safetensors``, checked against its ``.artifact.json`` when one is beside
    it), an ONNX artifact (``.onnx`` with its record) or a release bundle folder (with the bundle's own TTA)."""
    path = Path(path)
    if not path.exists():
        raise PredictError(f"{path}: no such file or folder (a .safetensors checkpoint, an .onnx artifact or a "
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
        return TorchPredictor.from_checkpoint(path)
    if path.suffix in (".pth", ".pt", ".bin"):
        raise PredictError(f"{path}: a {path.suffix} file holds weights without ferry's card (architecture, "
                           f"preprocessing, labels), so it cannot be run as it is; train or fine-tune from it with a "
                           f"teacher recipe (model.pretrained = \"{path}\") and use the checkpoint that writes")
    raise PredictError(f"{path}: not an artifact ferry can run (expected .safetensors, .onnx or a bundle folder)")
