"""Evaluate a model artifact (or an ensemble of them) on FER2013's test split, with or without test-time augmentation.

``python -m profiles.evaluate ARTIFACT [ARTIFACT ...] --data DIR|CSV [--tta none,flip,tencrop] [--weights 0.6,0.4]
[--split public|private|val] [--choose-weights] [--member-tta MODES|choose] [--card OUT.ensemble.json] [--no-cache]``

ARTIFACT is a ferry checkpoint (``.safetensors``; checked against its ``.artifact.json`` when one is beside it), an
ONNX artifact (``.onnx`` with its ``.artifact.json``) or a release bundle folder (``manifest.json`` + ``model.onnx``),
run by ``models.predict`` (the one predictor: the robot's resize, TTA views and merge). Data: a Kaggle-layout folder
(the images under ``test/`` whose file-name prefix is the split's, ``PublicTest_`` by default; faces without a FER2013
prefix count as PublicTest) or the Kaggle CSV (the split's Usage rows): the one definition of a test split,
``ferry.splits.pick_test_split``, which training's ``prepare()`` also uses. Several artifacts are evaluated as an
ensemble (``profiles.ensemble``): the weighted mean of their softmax probabilities (each model under the same TTA
unless ``--member-tta``), reported as log-probabilities. The last stdout line is one JSON object for the first TTA
mode: n, accuracy, ci98_low/high (Wilson, z = 2.33), ci95_low/high, normal-approximation CIs, per_class_recall,
macro_f1, confusion (rows = true class), and ``by_tta`` with the headline figures of every mode asked for.

Ensembles: ``--choose-weights`` picks the members' weights per TTA mode on the validation slice of Training (the
slice the members' cards were trained beside; PublicTest never chooses), by a grid over the simplex (step 0.05; ties
go to the lower validation NLL), and reports PublicTest with them. ``--card`` writes the result as an ensemble card
(``*.ensemble.json``: members by relative path and sha256, weights, TTA, the validation choice, test figures), which
is itself an ARTIFACT here: ``evaluate models/reference/x.ensemble.json`` re-evaluates it with its weights and TTA.
``--split val`` evaluates on that validation slice instead of PublicTest. ``--member-tta tencrop,flip`` gives each
member its own TTA mode; ``--member-tta choose --choose-weights --tta tencrop,flip,none`` picks a mode per member on
the validation slice as well (coordinate ascent from the best uniform mode), reported as ``per-member``. Members'
probabilities are cached on disk per model file, TTA mode and faces (``profiles.cache``; ``--cache-dir``,
``--no-cache``), so a second ensemble of the same members costs no model runs.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from ferry import stats
from ferry.data import DataError, load_csv, load_folder, resolve_data_dir
from ferry.splits import pick_test_split
from ferry_robot import LABELS
from ferry_robot import tta as tta_mod
from ferry_robot.classifier import usable_cores
from ferry_robot.preprocess import ContractError
from models.predict import PredictError, load_predictor
from profiles import ensemble as ens
from profiles.cache import ProbCache

log = logging.getLogger(__name__)


class EvaluateError(PredictError):
    """An artifact or data set cannot be evaluated (names the input and the fix)."""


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

def _label(spec: str | tuple[str, ...]) -> str:
    return spec if isinstance(spec, str) else ens.PER_MEMBER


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
    if len(arts) == 1 and str(arts[0]).endswith(ens.SUFFIX):
        card = arts[0]
        arts, card_weights, card_tta = ens.read_ensemble_card(card)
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
        member_tta = ens.member_ttas([member_tta] if isinstance(member_tta, str) else member_tta, len(arts))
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
    val = ens.load_val_split(data_dir, arts, preds) if (choose or split == "val") else None
    if split == "val":
        images, labels, content_hash = val[0], val[1], val[2]
    else:
        data = load_test_split(data_dir, split)
        images, labels, content_hash = data.images, data.labels, data.content_hash
    chosen: dict[str, dict] = {}
    if choose_tta:
        val_probs = {m: ens.member_probs(preds, val[0], m, desc=f"val {m}", cache=cache) for m in specs}
        picked = ens.choose_member_tta(val_probs, val[1], grid_step)
        log.info("evaluate: member TTA %s, weights %s chosen on the validation slice (n=%d, accuracy %.4f)",
                 picked["member_tta"], picked["weights"], picked["n"], picked["accuracy"])
        chosen.update(picked["uniform"])
        if len(set(picked["member_tta"])) > 1:
            specs = [tuple(picked["member_tta"]), *specs]
            chosen[ens.PER_MEMBER] = picked
        else:  # no member gained from another mode: the headline is the best uniform mode
            specs = [picked["member_tta"][0], *(m for m in specs if m != picked["member_tta"][0])]
            chosen[specs[0]] = picked  # the same weights, with the search's record
    by_tta, first = {}, None
    for spec in specs:
        name, w = _label(spec), weights
        if choose:
            if name not in chosen:
                probs = ens.member_probs(preds, val[0], spec, desc=f"val {name}", cache=cache)
                chosen[name] = ens.choose_weights(probs, val[1], grid_step)
            w = chosen[name]["weights"]
            log.info("evaluate: tta=%s: weights %s chosen on the validation slice (n=%d, accuracy %.4f)", name,
                     w, chosen[name]["n"], chosen[name]["accuracy"])
        scores = ens.ensemble_scores(preds, images, spec if isinstance(spec, str) else list(spec), w,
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
                           "merge": ens.MERGE}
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
    cores = usable_cores()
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
            log.info("evaluate: ensemble card %s", ens.write_ensemble_card(args.card, r, cmd))
    except (PredictError, DataError, ContractError, ValueError, OSError) as e:
        print(f"ferry-evaluate: error: {e}", file=sys.stderr)
        return 2
    for m, s in r["by_tta"].items():
        log.info("evaluate: %s on %s (%s), tta=%s: accuracy %.4f [98%% CI %.4f, %.4f] n=%d", r["artifact"], data,
                 r["split"], m, s["accuracy"], s["ci98_low"], s["ci98_high"], s["n"])
    print(json.dumps(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
