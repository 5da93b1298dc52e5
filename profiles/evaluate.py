"""Evaluate a model artifact (or an ensemble of them) on FER2013's test split, with or without test-time augmentation.

``python -m profiles.evaluate ARTIFACT [ARTIFACT ...] --data DIR|CSV [--tta none,flip,tencrop] [--weights 0.6,0.4]
[--split public|private|val] [--choose-weights] [--member-tta MODES|choose] [--card OUT.ensemble.json] [--no-cache]``

ARTIFACT is a ferry checkpoint (``.safetensors``; checked against its ``.artifact.json`` when one is beside it), an
ONNX artifact (``.onnx`` with its ``.artifact.json``) or a release bundle folder (``manifest.json`` + ``model.onnx``).
Data: a Kaggle-layout folder (the images under ``test/`` whose file-name prefix is the split's, ``PublicTest_`` by
default; faces without a FER2013 prefix count as PublicTest) or the Kaggle CSV (the split's Usage rows): the one
definition of a test split, ``ferry.splits.pick_test_split``, which training's ``prepare()`` also uses. Several artifacts are evaluated as an ensemble: the weighted mean of their softmax
probabilities (each model under the same TTA unless ``--member-tta``), reported as log-probabilities. TTA views and
their merge are the robot's own (``ferry_robot.tta``). The last stdout line is one JSON object for the first TTA
mode: n, accuracy,
ci98_low/high (Wilson, z = 2.33), ci95_low/high, normal-approximation CIs, per_class_recall, macro_f1, confusion
(rows = true class), and ``by_tta`` with the headline figures of every mode asked for.

Ensembles: ``--choose-weights`` picks the members' weights per TTA mode on the validation slice of Training (the
slice the members' cards were trained beside; PublicTest never chooses), by a grid over the simplex (step 0.05; ties
go to the lower validation NLL), and reports PublicTest with them. ``--card`` writes the result as an ensemble card
(``*.ensemble.json``: members by relative path and sha256, weights, TTA, the validation choice, test figures), which
is itself an ARTIFACT here: ``evaluate models/reference/x.ensemble.json`` re-evaluates it with its weights and TTA.
``--split val`` evaluates on that validation slice instead of PublicTest. ``--member-tta tencrop,flip`` gives each
member its own TTA mode; ``--member-tta choose --choose-weights --tta tencrop,flip,none`` picks a mode per member on
the validation slice as well (coordinate ascent from the best uniform mode), reported as ``per-member``. Members'
probabilities are cached on disk per model file, TTA mode and faces (``--cache-dir``, ``--no-cache``), so a second
ensemble of the same members costs no model runs.
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import os
import sys
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np

from ferry.data import DataError, load_csv, load_folder, resolve_data_dir
from ferry.splits import pick_test_split
from ferry_robot import LABELS
from ferry_robot import tta as tta_mod
from ferry_robot.preprocess import ContractError, Preprocess
from ferry import stats
from models import ensemble as ensemble_card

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
    model_file: Path

    @functools.cached_property
    def sha256(self) -> str:
        """The model file's sha256, which keys the probability cache (hashed on first use only)."""
        from ferry.io import sha256_file

        return sha256_file(self.model_file)

    def predict_logits(self, crops: Sequence[np.ndarray] | np.ndarray, batch_size: int = 256) -> np.ndarray:
        """Outputs on face crops of any size, no TTA."""
        return predict(self, crops, "none", batch_size)  # type: ignore[arg-type]


class TorchPredictor(_Base):
    output_kind = "logits"

    def __init__(self, path: Path):
        from models.checkpoint import load_model

        self.model_file = Path(path)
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

        self.model_file = Path(model_path)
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
            batch_size: int = 256, desc: str | None = None) -> np.ndarray:
    """Merged (N, K) outputs of ``pred`` on face crops under a TTA mode (resize -> views -> normalise -> merge);
    ``desc`` shows a progress bar (stderr) under that name."""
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


def log_softmax(x: np.ndarray) -> np.ndarray:
    z = x - x.max(axis=1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=1, keepdims=True))


class ProbCache:
    """Members' softmax probabilities on disk, one ``.npy`` per (model file, preprocessing, TTA mode, images): an
    ensemble search re-scores its members without running them again. ``root=None`` disables it."""

    FORMAT = "ferry.probs/1"

    def __init__(self, root: str | Path | None):
        self.root = Path(root) if root is not None else None
        self._images: dict[int, tuple[object, str]] = {}  # id -> (the array, its hash): held so no id is reused

    def _images_key(self, crops: Sequence[np.ndarray] | np.ndarray) -> str:
        import hashlib

        if id(crops) not in self._images:  # one hash per array per run (the same faces are asked for per member)
            h = hashlib.sha256()
            for c in crops if not isinstance(crops, np.ndarray) else (crops,):
                a = np.ascontiguousarray(c)
                h.update(f"{a.shape}{a.dtype}".encode())
                h.update(a.tobytes())
            self._images[id(crops)] = (crops, h.hexdigest())
        return self._images[id(crops)][1]

    def path(self, pred: Predictor, crops: Sequence[np.ndarray] | np.ndarray, tta: str) -> Path | None:
        if self.root is None:
            return None
        model = getattr(pred, "sha256", None)  # a predictor without a model file is not cached
        if model is None:
            return None
        import hashlib

        meta = {"format": self.FORMAT, "model": model, "preprocessing": pred.preprocess.to_dict(), "tta": tta,
                "output_kind": getattr(pred, "output_kind", "logits"), "images": self._images_key(crops)}
        return self.root / (hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()[:32] + ".npy")

    def probs(self, pred: Predictor, crops: Sequence[np.ndarray] | np.ndarray, tta: str,
              desc: str | None = None) -> np.ndarray:
        """``pred``'s (N, K) probabilities under ``tta``: from disk when cached, else computed and stored."""
        import hashlib

        where = self.path(pred, crops, tta)
        if where is not None and (where.exists() or where.is_symlink()):
            got = self._read(where, (len(crops), len(pred.labels)))
            if got is not None:
                return got
            log.warning("evaluate: ignoring a damaged or altered probability cache entry %s (recomputed)", where)
        s = predict(pred, crops, tta, desc=desc)
        out = (np.exp(log_softmax(s)) if getattr(pred, "output_kind", "logits") == "logits" else s).astype(np.float32)
        if where is not None:
            import io

            from ferry.io import write_bytes_atomic

            buf = io.BytesIO()
            np.save(buf, out)
            data = buf.getvalue()
            write_bytes_atomic(where, data)  # the entry first, then its hash: an entry without one is not trusted
            write_bytes_atomic(where.with_suffix(".sha256"), hashlib.sha256(data).hexdigest().encode())
        return out

    @staticmethod
    def _read(where: Path, shape: tuple[int, int]) -> np.ndarray | None:
        """The cached probabilities when the entry is a regular file of the expected size whose content hash matches
        the one written beside it, and they are finite probabilities; else None."""
        import hashlib
        import io

        try:
            if where.is_symlink() or not where.is_file() or where.stat().st_size > 64 + 4 * shape[0] * shape[1] * 2:
                return None
            data = where.read_bytes()
            if where.with_suffix(".sha256").read_text().strip() != hashlib.sha256(data).hexdigest():
                return None
            got = np.load(io.BytesIO(data), allow_pickle=False)
        except (OSError, ValueError, UnicodeDecodeError):
            return None
        if got.shape != shape or got.dtype != np.float32 or not np.isfinite(got).all() or (got < 0).any() or \
                not np.allclose(got.sum(1), 1.0, atol=1e-3):
            return None
        return got


def _per_member(tta: str | Sequence[str], m: int) -> list[str]:
    """One TTA mode per member: a single mode for all, or a list of ``m``."""
    ttas = [tta] * m if isinstance(tta, str) else list(tta)
    if len(ttas) != m:
        raise EvaluateError(f"{len(ttas)} member TTA modes for {m} members (give one mode per member)")
    for t in ttas:
        tta_mod.check_mode(t)
    return ttas


def member_probs(preds: Sequence[Predictor], crops: Sequence[np.ndarray] | np.ndarray,
                 tta: str | Sequence[str] = "none", desc: str | None = None,
                 cache: ProbCache | None = None) -> list[np.ndarray]:
    """Each member's (N, K) softmax probabilities under ``tta`` (one mode for all, or one per member; a member that
    outputs probabilities is kept); ``desc``: a progress bar per member; ``cache``: reuse probabilities on disk."""
    cache = cache or ProbCache(None)
    return [cache.probs(p, crops, t, None if desc is None else f"{desc} [{j + 1}/{len(preds)}]")
            for j, (p, t) in enumerate(zip(preds, _per_member(tta, len(preds))))]


def combine(probs: Sequence[np.ndarray], weights: Sequence[float] | None = None) -> np.ndarray:
    """Log of the weighted mean of the members' probabilities (weights normalised to sum 1)."""
    w = np.asarray(weights if weights is not None else [1.0] * len(probs), np.float64)
    w = w / w.sum()
    mix = sum(wi * pr.astype(np.float64) for wi, pr in zip(w, probs))
    return np.log(np.clip(mix, 1e-12, None)).astype(np.float32)


def ensemble_scores(preds: Sequence[Predictor], crops: Sequence[np.ndarray] | np.ndarray,
                    tta: str | Sequence[str] = "none", weights: Sequence[float] | None = None,
                    desc: str | None = None, cache: ProbCache | None = None) -> np.ndarray:
    """One model: its merged outputs (with an enabled ``cache``: its cached log-probabilities, the same argmax).
    Several: log of the weighted mean of their softmax probabilities (``tta``: one mode for all members or one per
    member)."""
    if len(preds) == 1 and (cache is None or cache.root is None):
        return predict(preds[0], crops, _per_member(tta, 1)[0], desc=desc)
    if len(preds) == 1:
        return np.log(np.clip(member_probs(preds, crops, tta, desc, cache)[0], 1e-12, None))
    return combine(member_probs(preds, crops, tta, desc, cache), weights)


def simplex_grid(m: int, step: float = 0.05) -> np.ndarray:
    """Every weight vector of ``m`` members on a grid of ``step`` that sums to 1, (G, m); each member >= 0."""
    k = round(1 / step)
    if m < 1 or abs(k * step - 1) > 1e-9:
        raise ValueError(f"simplex_grid: need m >= 1 and 1/step an integer, got m={m}, step={step}")

    def parts(n: int, left: int):
        if n == 1:
            yield (left,)
            return
        for i in range(left + 1):
            for rest in parts(n - 1, left - i):
                yield (i, *rest)

    return np.array(list(parts(m, k)), np.float64) / k


def choose_weights(probs: Sequence[np.ndarray], labels: np.ndarray, step: float = 0.05) -> dict:
    """The grid weights with the best accuracy of the combined ``probs`` against ``labels`` (ties: the lower mean
    NLL, then the first). Returns weights, accuracy, nll, n and how many grid points tied on accuracy."""
    labels = np.asarray(labels)
    if not probs or any(len(p) != len(labels) for p in probs):
        raise ValueError("choose_weights: every member needs one probability row per label")
    grid = simplex_grid(len(probs), step)
    stack = np.stack([p.astype(np.float64) for p in probs])  # (m, N, K)
    n, k = stack.shape[1:]
    flat = stack.reshape(len(probs), n * k)
    true = stack[:, np.arange(n), labels]  # (m, N): each member's probability of the true class
    acc, nll = np.empty(len(grid)), np.empty(len(grid))
    for i in range(0, len(grid), 128):  # (128, N, K) at a time: 6 members on a 0.05 grid are 53,130 points
        g = grid[i:i + 128]
        acc[i:i + 128] = ((g @ flat).reshape(len(g), n, k).argmax(2) == labels[None]).mean(1)
        nll[i:i + 128] = -np.log(np.clip(g @ true, 1e-12, None)).mean(1)
    best = np.flatnonzero(acc == acc.max())
    g = int(best[np.argmin(nll[best])])
    return {"weights": grid[g].tolist(), "accuracy": float(acc[g]), "nll": float(nll[g]), "n": int(len(labels)),
            "grid_step": step, "ties_on_accuracy": int(best.size)}


def choose_member_tta(val_probs: dict[str, list[np.ndarray]], labels: np.ndarray, step: float = 0.05,
                      max_passes: int = 3) -> dict:
    """A TTA mode per member and the weights with it, chosen on validation probabilities ``val_probs[mode][member]``
    by coordinate ascent: start from the best single mode for all members, then change one member's mode at a time
    while the chosen weights' (accuracy, -NLL) strictly improves. The result is never worse on the validation slice
    than the best uniform mode. Returns ``choose_weights``'s fields plus member_tta, uniform (each mode's own choice)
    and steps (the changes made)."""
    modes = list(val_probs)
    if not modes:
        raise ValueError("choose_member_tta: no TTA modes")
    m = len(val_probs[modes[0]])

    def score(r: dict) -> tuple[float, float]:
        return r["accuracy"], -r["nll"]

    uniform = {t: choose_weights(val_probs[t], labels, step) for t in modes}
    start = max(modes, key=lambda t: score(uniform[t]))
    assign, cur, steps = [start] * m, uniform[start], []
    for _ in range(max_passes):
        changed = False
        for j in range(m):
            for t in modes:
                if t == assign[j]:
                    continue
                cand = [*assign[:j], t, *assign[j + 1:]]
                r = choose_weights([val_probs[cand[i]][i] for i in range(m)], labels, step)
                if score(r) > score(cur):
                    assign, cur, changed = cand, r, True
                    steps.append({"member": j, "tta": t, "accuracy": r["accuracy"], "nll": r["nll"]})
        if not changed:
            break
    return {**cur, "member_tta": assign, "uniform": uniform, "steps": steps}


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


def load_test_split(data: str | Path, split: str = "public"):
    """A FER2013 test split (``ferry.splits.pick_test_split``: PublicTest by default) of a folder's ``test/`` images
    or of the Kaggle CSV; a source without that split is an EvaluateError naming the splits it holds."""
    p = Path(data)
    try:
        if p.is_file() and p.suffix.lower() == ".csv":
            return pick_test_split(load_csv(p), split)
        if p.is_dir():
            if not (p / "test").is_dir():
                raise EvaluateError(f"{p}: has no test/ folder (expected test/<class>/*.jpg); pass the FER2013 "
                                    f"folder or the Kaggle fer2013.csv")
            return pick_test_split(load_folder(p, subdirs=("test",)), split)
    except DataError as e:
        raise EvaluateError(str(e)) from None
    raise EvaluateError(f"{p}: neither a FER2013 folder nor a .csv file")


ENSEMBLE_SUFFIX = ensemble_card.SUFFIX
PER_MEMBER = ensemble_card.PER_MEMBER  # the by_tta / card name of an ensemble whose members each have their own TTA
MERGE_ENSEMBLE = ensemble_card.MERGE
_SPLIT_KEYS = ("val_fraction", "drop_leaked", "drop_blank", "drop_conflicts", "seed")


def read_ensemble_card(path: str | Path) -> tuple[list[Path], list[float], str | list[str]]:
    """(member paths, weights, TTA) of an ensemble card (``models.ensemble``: members verified by sha256, weights
    and modes validated) — TTA one mode, or one per member when the card's ``tta`` is ``per-member``."""
    try:
        card = ensemble_card.read(path)
    except ensemble_card.CardError as e:
        raise EvaluateError(str(e)) from e
    return list(card.members), list(card.weights), card.tta if isinstance(card.tta, str) else list(card.tta)


def write_ensemble_card(out: str | Path, result: dict, command: str = "") -> Path:
    """Write ``result`` (an ensemble's ``evaluate`` with chosen weights) as ``out`` (a ``*.ensemble.json``); with
    a per-member TTA each member carries its own ``tta``."""
    from ferry.io import sha256_file, write_json_atomic

    out = Path(out)
    if not out.name.endswith(ENSEMBLE_SUFFIX):
        raise EvaluateError(f"{out}: an ensemble card's name ends in {ENSEMBLE_SUFFIX}")
    ens = result["ensemble"]
    members = [{"path": os.path.relpath(Path(m).resolve(), out.parent.resolve()), "sha256": sha256_file(m)}
               for m in ens["members"]]
    for m, t in zip(members, result.get("member_tta") or ()):
        m["tta"] = t
    card = {"kind": "ensemble", "members": members, "weights": ens["weights"], "tta": result["tta"],
            "merge": MERGE_ENSEMBLE, "chosen_on": ens.get("chosen_on"), "data_hash": result["data_hash"],
            "test": {k: result[k] for k in ("n", "accuracy", "ci98_low", "ci98_high", "ci95_low", "ci95_high",
                                            "macro_f1", "per_class_recall")},
            "by_tta": result["by_tta"], "command": command}
    write_json_atomic(out, card)
    return out


def _data_config(pred: Predictor) -> dict | None:
    card = getattr(pred, "card", None) or {}
    data = (card.get("config") or {}).get("data")
    return {k: data[k] for k in _SPLIT_KEYS if k in data} if isinstance(data, dict) else None


def load_val_split(data_dir: str | Path, arts: Sequence[str | Path], preds: Sequence[Predictor]):
    """The validation slice of Training the members were selected on: their cards' data split (val_fraction, drops,
    seed) must agree; a member without one (ONNX, bundle) takes the training defaults. Returns (images, labels,
    content_hash, split config)."""
    from ferry.data import load
    from ferry.splits import DataConfig, prepare

    cfgs = {str(a): _data_config(p) for a, p in zip(arts, preds)}
    known = {a: c for a, c in cfgs.items() if c is not None}
    if len({json.dumps(c, sort_keys=True) for c in known.values()}) > 1:
        raise EvaluateError("the members were trained on different validation slices, so no one slice is held out "
                            "from all of them: " + "; ".join(f"{a}: {c}" for a, c in known.items()))
    cfg = DataConfig(**next(iter(known.values()))) if known else DataConfig()
    if len(known) < len(cfgs):
        log.warning("evaluate: %s carry no training data config; the validation slice is %s",
                    [a for a in cfgs if a not in known], cfg)
    data = load(data_dir)
    pre = Preprocess(size=tuple(data.images.shape[1:3]))  # keep the source pixels; each member resizes them itself
    prep = prepare(cfg, pre, data)
    return prep.val_x, prep.val_y, data.content_hash, {k: getattr(cfg, k) for k in _SPLIT_KEYS}


def _label(spec: str | tuple[str, ...]) -> str:
    return spec if isinstance(spec, str) else PER_MEMBER


def evaluate(artifacts: str | Path | Sequence[str | Path], data_dir: str | Path, threads: int = 2,
             tta: str | Sequence[str] = "none", weights: Sequence[float] | None = None, split: str = "public",
             choose: bool = False, grid_step: float = 0.05, member_tta: str | Sequence[str] | None = None,
             cache: ProbCache | None = None) -> dict:
    """Accuracy of ``artifacts`` (one, an ensemble, or an ensemble card) on the test split (or ``split="val"``)
    under each TTA mode in ``tta``; ``choose`` picks an ensemble's weights per mode on the validation slice.
    ``member_tta``: one TTA mode per member (evaluated instead of ``tta``), or ``"choose"`` (with ``choose``): a mode
    per member picked on the validation slice among ``tta``'s modes (``choose_member_tta``), reported as
    ``per-member`` before the uniform modes. ``cache``: members' probabilities on disk (``ProbCache``)."""
    arts = [artifacts] if isinstance(artifacts, (str, Path)) else list(artifacts)
    modes = [tta] if isinstance(tta, str) else list(tta)
    for m in modes:
        if m != "auto":
            tta_mod.check_mode(m)
    split = "public" if split == "test" else split  # "test": the name before PrivateTest could be asked for
    if split not in ("public", "private", "val"):
        raise EvaluateError(f"split must be 'public', 'private' or 'val', got {split!r}")
    card_tta = None
    if len(arts) == 1 and str(arts[0]).endswith(ENSEMBLE_SUFFIX):
        card = arts[0]
        arts, card_weights, card_tta = read_ensemble_card(card)
        weights = card_weights if weights is None else weights
        log.info("evaluate: ensemble card %s: %d members, weights %s, tta %s", card, len(arts), card_weights, card_tta)
    if weights is not None and len(weights) != len(arts):
        raise EvaluateError(f"--weights has {len(weights)} values for {len(arts)} artifacts")
    if choose and (len(arts) < 2 or weights is not None):
        raise EvaluateError("--choose-weights needs an ensemble (>= 2 artifacts) and no --weights")
    if choose and split == "val":
        raise EvaluateError("--choose-weights chooses on the validation slice and reports the test split; with "
                            "--split val it would report the slice it chose on — drop --split val")
    choose_tta = isinstance(member_tta, str) and member_tta == "choose"
    if choose_tta and not choose:
        raise EvaluateError("--member-tta choose picks the members' modes on the validation slice: it needs "
                            "--choose-weights")
    if member_tta is not None and not choose_tta:
        member_tta = _per_member([member_tta] if isinstance(member_tta, str) else member_tta, len(arts))
    preds = [load_predictor(a, threads) for a in arts]
    for a, p in zip(arts, preds):
        if tuple(p.labels) != tuple(LABELS):
            raise EvaluateError(f"{a}: label order {p.labels} differs from FER2013's {LABELS}")
    own = card_tta or getattr(preds[0], "tta", "none")  # "auto": a card's or a release bundle's own TTA, else none
    own = own if isinstance(own, str) else tuple(own)
    specs: list[str | tuple[str, ...]] = list(dict.fromkeys(own if m == "auto" else m for m in modes))
    if isinstance(member_tta, list):
        specs = [tuple(member_tta)]
    if choose_tta and any(not isinstance(s, str) for s in specs):
        raise EvaluateError("--member-tta choose picks among uniform modes: pass them with --tta (e.g. "
                            "tencrop,flip,none), not a card's per-member TTA")
    cache = cache or ProbCache(None)
    val = load_val_split(data_dir, arts, preds) if (choose or split == "val") else None
    if split == "val":
        images, labels, content_hash = val[0], val[1], val[2]
    else:
        data = load_test_split(data_dir, split)
        images, labels, content_hash = data.images, data.labels, data.content_hash
    chosen: dict[str, dict] = {}
    if choose_tta:
        val_probs = {m: member_probs(preds, val[0], m, desc=f"val {m}", cache=cache) for m in specs}
        picked = choose_member_tta(val_probs, val[1], grid_step)
        log.info("evaluate: member TTA %s, weights %s chosen on the validation slice (n=%d, accuracy %.4f)",
                 picked["member_tta"], picked["weights"], picked["n"], picked["accuracy"])
        chosen.update(picked["uniform"])
        if len(set(picked["member_tta"])) > 1:
            specs = [tuple(picked["member_tta"]), *specs]
            chosen[PER_MEMBER] = picked
        else:  # no member gained from another mode: the headline is the best uniform mode
            specs = [picked["member_tta"][0], *(m for m in specs if m != picked["member_tta"][0])]
            chosen[specs[0]] = picked  # the same weights, with the search's record
    by_tta, first = {}, None
    for spec in specs:
        name, w = _label(spec), weights
        if choose:
            if name not in chosen:
                chosen[name] = choose_weights(member_probs(preds, val[0], spec, desc=f"val {name}", cache=cache),
                                              val[1], grid_step)
            w = chosen[name]["weights"]
            log.info("evaluate: tta=%s: weights %s chosen on the validation slice (n=%d, accuracy %.4f)", name,
                     w, chosen[name]["n"], chosen[name]["accuracy"])
        scores = ensemble_scores(preds, images, spec if isinstance(spec, str) else list(spec), w,
                                 desc=f"{split} {name}", cache=cache)
        r = stats.classification_summary(labels, scores.argmax(1), LABELS)
        by_tta[name] = {k: r[k] for k in ("n", "accuracy", "ci98_low", "ci98_high", "macro_f1")}
        if not isinstance(spec, str):
            by_tta[name]["member_tta"] = list(spec)
        if choose:
            by_tta[name]["weights"] = w
        if first is None:
            first, first_w = r, w
            first["tta"] = name
            if not isinstance(spec, str):
                first["member_tta"] = list(spec)
    out = dict(first)
    out.update(artifact=str(arts[0]) if len(arts) == 1 else [str(a) for a in arts], data=str(data_dir),
               split=split, data_hash=content_hash, by_tta=by_tta, tta_merge=tta_mod.MERGE)
    if len(arts) > 1:
        w = np.asarray(first_w if first_w is not None else [1.0] * len(arts), np.float64)
        out["ensemble"] = {"members": [str(a) for a in arts], "weights": (w / w.sum()).tolist(),
                           "merge": MERGE_ENSEMBLE}
        if choose:
            out["ensemble"]["chosen_on"] = {"split": "val", **val[3], **chosen[out["tta"]]}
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
    ap.add_argument("--split", choices=("public", "private", "val", "test"), default="public",
                    help="public = PublicTest (default; 'test' is the same); private = PrivateTest (by the Kaggle "
                         "file prefix or the CSV's Usage); val = the validation slice of Training the models chose on")
    ap.add_argument("--choose-weights", action="store_true",
                    help="ensemble: choose the weights per TTA mode on the validation slice, report test with them")
    ap.add_argument("--member-tta", help="ensemble: one TTA mode per member, comma-separated (evaluated instead of "
                                         "--tta), or 'choose' (with --choose-weights): a mode per member picked on "
                                         "the validation slice among --tta's modes")
    ap.add_argument("--card", help="with --choose-weights: write the ensemble card (NAME.ensemble.json) here")
    ap.add_argument("--cache-dir", help="members' probabilities per model file, TTA and faces, reused by later runs "
                                        "(default $FERRY_CACHE_DIR/probs, i.e. ~/.cache/ferry/probs)")
    ap.add_argument("--no-cache", action="store_true", help="do not read or write the probability cache")
    args = ap.parse_args(argv)
    from ferry.config import setup_logging

    setup_logging()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if not 1 <= args.threads <= cores:
        ap.error(f"--threads must be in [1, {cores}] (the cores this process may use), got {args.threads}")
    modes = [m.strip() for m in args.tta.split(",") if m.strip()]
    bad = [m for m in modes if m not in tta_mod.MODES and m != "auto"]
    if bad or not modes:
        ap.error(f"--tta: unknown mode(s) {bad or [args.tta]}; choose from {list(tta_mod.MODES)}")
    data = resolve_data_dir(args.data)
    if data is None:
        ap.error("no dataset: pass --data DIR (or the Kaggle CSV) or set FER2013_DIR")
    if args.card and not (args.choose_weights and args.split in ("public", "test")):
        ap.error("--card needs --choose-weights (weights chosen on the validation slice) and the test split")
    member_tta = None
    if args.member_tta:
        member_tta = "choose" if args.member_tta.strip() == "choose" else \
            [m.strip() for m in args.member_tta.split(",") if m.strip()]
        bad = [m for m in ([] if member_tta == "choose" else member_tta) if m not in tta_mod.MODES]
        if bad:
            ap.error(f"--member-tta: unknown mode(s) {bad}; choose from {list(tta_mod.MODES)} or 'choose'")
    if args.no_cache:
        cache = ProbCache(None)
    else:
        from ferry.data import default_cache_dir

        cache = ProbCache(args.cache_dir or default_cache_dir() / "probs")
    try:
        r = evaluate(args.artifact, data, args.threads, modes, args.weights, args.split, args.choose_weights,
                     member_tta=member_tta, cache=cache)
        if args.card:
            cmd = "python -m profiles.evaluate " + " ".join(argv if argv is not None else sys.argv[1:])
            log.info("evaluate: ensemble card %s", write_ensemble_card(args.card, r, cmd))
    except (EvaluateError, DataError, ContractError, ValueError, OSError) as e:
        print(f"ferry-evaluate: error: {e}", file=sys.stderr)
        return 2
    for m, s in r["by_tta"].items():
        log.info("evaluate: %s on %s (%s), tta=%s: accuracy %.4f [98%% CI %.4f, %.4f] n=%d", r["artifact"], data,
                 r["split"], m, s["accuracy"], s["ci98_low"], s["ci98_high"], s["n"])
    print(json.dumps(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
