"""Evaluate a model artifact (or an ensemble of them) on FER2013's test split, with or without test-time augmentation.

``python -m profiles.evaluate ARTIFACT [ARTIFACT ...] --data DIR|CSV [--tta none,flip,tencrop] [--weights 0.6,0.4]
[--split test|val] [--choose-weights] [--card OUT.ensemble.json]``

ARTIFACT is a ferry checkpoint (``.safetensors``; checked against its ``.artifact.json`` when one is beside it), an
ONNX artifact (``.onnx`` with its ``.artifact.json``) or a release bundle folder (``manifest.json`` + ``model.onnx``).
Data: a Kaggle-layout folder (every image under ``test/``, whatever its file-name prefix) or the Kaggle CSV (its
``PublicTest`` rows). Several artifacts are evaluated as an ensemble: the weighted mean of their softmax
probabilities (each model under the same TTA), reported as log-probabilities. TTA views and their merge are the
robot's own (``ferry_robot.tta``). The last stdout line is one JSON object for the first TTA mode: n, accuracy,
ci98_low/high (Wilson, z = 2.33), ci95_low/high, normal-approximation CIs, per_class_recall, macro_f1, confusion
(rows = true class), and ``by_tta`` with the headline figures of every mode asked for.

Ensembles: ``--choose-weights`` picks the members' weights per TTA mode on the validation slice of Training (the
slice the members' cards were trained beside; PublicTest never chooses), by a grid over the simplex (step 0.05; ties
go to the lower validation NLL), and reports PublicTest with them. ``--card`` writes the result as an ensemble card
(``*.ensemble.json``: members by relative path and sha256, weights, TTA, the validation choice, test figures), which
is itself an ARTIFACT here: ``evaluate models/reference/x.ensemble.json`` re-evaluates it with its weights and TTA.
``--split val`` evaluates on that validation slice instead of PublicTest.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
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


def member_probs(preds: Sequence[Predictor], crops: Sequence[np.ndarray] | np.ndarray, tta: str = "none",
                 desc: str | None = None) -> list[np.ndarray]:
    """Each member's (N, K) softmax probabilities under ``tta`` (a member that outputs probabilities is kept);
    ``desc``: a progress bar per member."""
    out = []
    for j, p in enumerate(preds):
        s = predict(p, crops, tta, desc=None if desc is None else f"{desc} [{j + 1}/{len(preds)}]")
        out.append(np.exp(log_softmax(s)) if getattr(p, "output_kind", "logits") == "logits" else s)
    return out


def combine(probs: Sequence[np.ndarray], weights: Sequence[float] | None = None) -> np.ndarray:
    """Log of the weighted mean of the members' probabilities (weights normalised to sum 1)."""
    w = np.asarray(weights if weights is not None else [1.0] * len(probs), np.float64)
    w = w / w.sum()
    mix = sum(wi * pr.astype(np.float64) for wi, pr in zip(w, probs))
    return np.log(np.clip(mix, 1e-12, None)).astype(np.float32)


def ensemble_scores(preds: Sequence[Predictor], crops: Sequence[np.ndarray] | np.ndarray, tta: str = "none",
                    weights: Sequence[float] | None = None, desc: str | None = None) -> np.ndarray:
    """One model: its merged outputs. Several: log of the weighted mean of their softmax probabilities."""
    if len(preds) == 1:
        return predict(preds[0], crops, tta, desc=desc)
    return combine(member_probs(preds, crops, tta, desc), weights)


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
    true = stack[:, np.arange(len(labels)), labels]  # (m, N): each member's probability of the true class
    acc, nll = np.empty(len(grid)), np.empty(len(grid))
    for i in range(0, len(grid), 128):  # (128, N, K) at a time: 5 members on a 0.05 grid are 10,626 points
        g = grid[i:i + 128]
        acc[i:i + 128] = (np.einsum("gm,mnk->gnk", g, stack).argmax(2) == labels[None]).mean(1)
        nll[i:i + 128] = -np.log(np.clip(g @ true, 1e-12, None)).mean(1)
    best = np.flatnonzero(acc == acc.max())
    g = int(best[np.argmin(nll[best])])
    return {"weights": grid[g].tolist(), "accuracy": float(acc[g]), "nll": float(nll[g]), "n": int(len(labels)),
            "grid_step": step, "ties_on_accuracy": int(best.size)}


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


ENSEMBLE_SUFFIX = ".ensemble.json"
MERGE_ENSEMBLE = "log of the weighted mean of the members' softmax probabilities"
_SPLIT_KEYS = ("val_fraction", "drop_leaked", "drop_blank", "drop_conflicts", "seed")


def read_ensemble_card(path: str | Path) -> tuple[list[Path], list[float], str]:
    """(member paths, weights, TTA mode) of an ensemble card; every member must exist and match its sha256."""
    from ferry.io import sha256_file

    path = Path(path)
    try:
        d = json.loads(path.read_text())
        members, weights, tta = d["members"], [float(w) for w in d["weights"]], str(d["tta"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise EvaluateError(f"{path}: not a readable ensemble card ({type(e).__name__}: {e}); it needs members "
                            f"[{{path, sha256}}], weights and tta — write one with --choose-weights --card") from e
    if len(members) != len(weights) or len(members) < 2:
        raise EvaluateError(f"{path}: {len(members)} members and {len(weights)} weights; an ensemble needs >= 2 "
                            f"members and one weight each")
    paths, problems = [], []
    for m in members:
        p = (path.parent / m["path"]).resolve()
        if not p.exists():
            problems.append(f"member {m['path']} is missing (looked for {p})")
        elif (got := sha256_file(p)) != m["sha256"]:
            problems.append(f"member {m['path']} has changed (sha256 {got[:12]}… ≠ the card's {m['sha256'][:12]}…)")
        paths.append(p)
    if problems:
        raise EvaluateError(f"{path}: " + "; ".join(problems) + " — restore the members or re-choose the weights")
    tta_mod.check_mode(tta)
    return paths, weights, tta


def write_ensemble_card(out: str | Path, result: dict, command: str = "") -> Path:
    """Write ``result`` (an ensemble's ``evaluate`` with chosen weights) as ``out`` (a ``*.ensemble.json``)."""
    from ferry.io import sha256_file, write_json_atomic

    out = Path(out)
    if not out.name.endswith(ENSEMBLE_SUFFIX):
        raise EvaluateError(f"{out}: an ensemble card's name ends in {ENSEMBLE_SUFFIX}")
    ens = result["ensemble"]
    members = [{"path": os.path.relpath(Path(m).resolve(), out.parent.resolve()), "sha256": sha256_file(m)}
               for m in ens["members"]]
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


def evaluate(artifacts: str | Path | Sequence[str | Path], data_dir: str | Path, threads: int = 2,
             tta: str | Sequence[str] = "none", weights: Sequence[float] | None = None, split: str = "test",
             choose: bool = False, grid_step: float = 0.05) -> dict:
    """Accuracy of ``artifacts`` (one, an ensemble, or an ensemble card) on the test split (or ``split="val"``)
    under each TTA mode in ``tta``; ``choose`` picks an ensemble's weights per mode on the validation slice."""
    arts = [artifacts] if isinstance(artifacts, (str, Path)) else list(artifacts)
    modes = [tta] if isinstance(tta, str) else list(tta)
    for m in modes:
        if m != "auto":
            tta_mod.check_mode(m)
    if split not in ("test", "val"):
        raise EvaluateError(f"split must be 'test' or 'val', got {split!r}")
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
    preds = [load_predictor(a, threads) for a in arts]
    own = card_tta or getattr(preds[0], "tta", "none")  # "auto": a card's or a release bundle's own TTA, else none
    modes = list(dict.fromkeys(own if m == "auto" else m for m in modes))
    for a, p in zip(arts, preds):
        if tuple(p.labels) != tuple(LABELS):
            raise EvaluateError(f"{a}: label order {p.labels} differs from FER2013's {LABELS}")
    val = load_val_split(data_dir, arts, preds) if (choose or split == "val") else None
    if split == "val":
        images, labels, content_hash = val[0], val[1], val[2]
    else:
        data = load_test_split(data_dir)
        images, labels, content_hash = data.images, data.labels, data.content_hash
    by_tta, chosen, first = {}, {}, None
    for m in modes:
        w = weights
        if choose:
            chosen[m] = choose_weights(member_probs(preds, val[0], m, desc=f"val {m}"), val[1], grid_step)
            w = chosen[m]["weights"]
            log.info("evaluate: tta=%s: weights %s chosen on the validation slice (n=%d, accuracy %.4f)", m,
                     w, chosen[m]["n"], chosen[m]["accuracy"])
        scores = ensemble_scores(preds, images, m, w, desc=f"{split} {m}")
        r = stats.classification_summary(labels, scores.argmax(1), LABELS)
        by_tta[m] = {k: r[k] for k in ("n", "accuracy", "ci98_low", "ci98_high", "macro_f1")}
        if choose:
            by_tta[m]["weights"] = w
        if first is None:
            first, first_w = r, w
            first["tta"] = m
    out = dict(first)
    out.update(artifact=str(arts[0]) if len(arts) == 1 else [str(a) for a in arts], data=str(data_dir),
               split=split, data_hash=content_hash, by_tta=by_tta, tta_merge=tta_mod.MERGE)
    if len(arts) > 1:
        w = np.asarray(first_w if first_w is not None else [1.0] * len(arts), np.float64)
        out["ensemble"] = {"members": [str(a) for a in arts], "weights": (w / w.sum()).tolist(),
                           "merge": MERGE_ENSEMBLE}
        if choose:
            out["ensemble"]["chosen_on"] = {"split": "val", **val[3], **chosen[modes[0]]}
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
    ap.add_argument("--split", choices=("test", "val"), default="test",
                    help="test = PublicTest (default); val = the validation slice of Training the models chose on")
    ap.add_argument("--choose-weights", action="store_true",
                    help="ensemble: choose the weights per TTA mode on the validation slice, report test with them")
    ap.add_argument("--card", help="with --choose-weights: write the ensemble card (NAME.ensemble.json) here")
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
    if args.card and not (args.choose_weights and args.split == "test"):
        ap.error("--card needs --choose-weights (weights chosen on the validation slice) and the test split")
    try:
        r = evaluate(args.artifact, data, args.threads, modes, args.weights, args.split, args.choose_weights)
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
