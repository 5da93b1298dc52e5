"""Ensembles of predictors: the members' probabilities (each under its own TTA, cached on disk), their weighted
mean, the weights and per-member TTA chosen on the validation slice of Training, and the ensemble card's IO
(``models.ensemble`` is the card's schema)."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from ferry_robot import tta as tta_mod
from ferry_robot.preprocess import Preprocess
from models import ensemble as ensemble_card
from models.predict import PredictError, Predictor, predict
from profiles.cache import ProbCache

log = logging.getLogger(__name__)

SUFFIX = ensemble_card.SUFFIX
PER_MEMBER = ensemble_card.PER_MEMBER  # the by_tta / card name of an ensemble whose members each have their own TTA
MERGE = ensemble_card.MERGE
_SPLIT_KEYS = ("val_fraction", "drop_leaked", "drop_blank", "drop_conflicts", "seed")


class EnsembleError(PredictError):
    """An ensemble cannot be formed as asked (names the input and the fix)."""


def member_ttas(tta: str | Sequence[str], m: int) -> list[str]:
    """One TTA mode per member: a single mode for all, or a list of ``m``."""
    ttas = [tta] * m if isinstance(tta, str) else list(tta)
    if len(ttas) != m:
        raise EnsembleError(f"{len(ttas)} member TTA modes for {m} members (give one mode per member)")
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
            for j, (p, t) in enumerate(zip(preds, member_ttas(tta, len(preds))))]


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
        return predict(preds[0], crops, member_ttas(tta, 1)[0], desc=desc)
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


def read_ensemble_card(path: str | Path) -> tuple[list[Path], list[float], str | list[str]]:
    """(member paths, weights, TTA) of an ensemble card (``models.ensemble``: members verified by sha256, weights
    and modes validated) — TTA one mode, or one per member when the card's ``tta`` is ``per-member``."""
    try:
        card = ensemble_card.read(path)
    except ensemble_card.CardError as e:
        raise EnsembleError(str(e)) from e
    return list(card.members), list(card.weights), card.tta if isinstance(card.tta, str) else list(card.tta)


def write_ensemble_card(out: str | Path, result: dict, command: str = "") -> Path:
    """Write ``result`` (an ensemble's ``evaluate`` with chosen weights) as ``out`` (a ``*.ensemble.json``); with
    a per-member TTA each member carries its own ``tta``."""
    from ferry.io import sha256_file, write_json_atomic

    out = Path(out)
    if not out.name.endswith(SUFFIX):
        raise EnsembleError(f"{out}: an ensemble card's name ends in {SUFFIX}")
    ens = result["ensemble"]
    members = [{"path": os.path.relpath(Path(m).resolve(), out.parent.resolve()), "sha256": sha256_file(m)}
               for m in ens["members"]]
    for m, t in zip(members, result.get("member_tta") or ()):
        m["tta"] = t
    card = {"kind": "ensemble", "members": members, "weights": ens["weights"], "tta": result["tta"],
            "merge": MERGE, "chosen_on": ens.get("chosen_on"), "data_hash": result["data_hash"],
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
        raise EnsembleError("the members were trained on different validation slices, so no one slice is held out "
                            "from all of them: " + "; ".join(f"{a}: {c}" for a, c in known.items()))
    cfg = DataConfig(**next(iter(known.values()))) if known else DataConfig()
    if len(known) < len(cfgs):
        log.warning("evaluate: %s carry no training data config; the validation slice is %s",
                    [a for a in cfgs if a not in known], cfg)
    data = load(data_dir)
    pre = Preprocess(size=tuple(data.images.shape[1:3]))  # keep the source pixels; each member resizes them itself
    prep = prepare(cfg, pre, data)
    return prep.val_x, prep.val_y, data.content_hash, {k: getattr(cfg, k) for k in _SPLIT_KEYS}
