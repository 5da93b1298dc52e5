"""Accuracy statistics: binomial confidence intervals and the paired McNemar test.

z95 = 1.96 and z98 = 2.33 as in the paper (two-sided); Wilson is the default interval, the normal approximation
(the paper's ``p ± z·sqrt(p(1-p)/n)``) is reported beside it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from scipy import stats as _st

Z95 = 1.96
Z98 = 2.33


def wilson_ci(k: int, n: int, z: float = Z98) -> tuple[float, float]:
    """Wilson score interval for k successes out of n."""
    if n <= 0:
        raise ValueError(f"n must be > 0, got {n}")
    if not 0 <= k <= n:
        raise ValueError(f"k must be in [0, n={n}], got {k}")
    p = k / n
    z2 = z * z
    den = 1 + z2 / n
    centre = (p + z2 / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def normal_ci(k: int, n: int, z: float = Z98) -> tuple[float, float]:
    """Normal-approximation (Wald) interval p ± z·sqrt(p(1-p)/n), clipped to [0, 1]."""
    if n <= 0:
        raise ValueError(f"n must be > 0, got {n}")
    p = k / n
    half = z * math.sqrt(p * (1 - p) / n)
    return max(0.0, p - half), min(1.0, p + half)


def accuracy_summary(correct: np.ndarray) -> dict[str, float | int]:
    """n, accuracy and its Wilson/normal CIs at 95 % and 98 % from a boolean vector."""
    correct = np.asarray(correct, dtype=bool)
    n, k = int(correct.size), int(correct.sum())
    w95, w98 = wilson_ci(k, n, Z95), wilson_ci(k, n, Z98)
    n95, n98 = normal_ci(k, n, Z95), normal_ci(k, n, Z98)
    return {
        "n": n,
        "correct": k,
        "accuracy": k / n,
        "ci95_low": w95[0], "ci95_high": w95[1],
        "ci98_low": w98[0], "ci98_high": w98[1],
        "normal_ci95_low": n95[0], "normal_ci95_high": n95[1],
        "normal_ci98_low": n98[0], "normal_ci98_high": n98[1],
    }


def confusion_matrix(y_true: np.ndarray, y_pred: np.ndarray, num_classes: int) -> np.ndarray:
    """Rows = true class, columns = predicted class."""
    cm = np.zeros((num_classes, num_classes), dtype=np.int64)
    np.add.at(cm, (np.asarray(y_true), np.asarray(y_pred)), 1)
    return cm


def per_class_recall(cm: np.ndarray) -> np.ndarray:
    support = cm.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(support > 0, np.diag(cm) / np.maximum(support, 1), np.nan)


def macro_f1(cm: np.ndarray) -> float:
    tp = np.diag(cm).astype(float)
    prec = tp / np.maximum(cm.sum(axis=0), 1)
    rec = tp / np.maximum(cm.sum(axis=1), 1)
    f1 = np.where(prec + rec > 0, 2 * prec * rec / np.maximum(prec + rec, 1e-12), 0.0)
    return float(f1.mean())


def classification_summary(y_true: np.ndarray, y_pred: np.ndarray, labels: Sequence[str]) -> dict[str, Any]:
    """The summary every evaluation writes (training cards, ``nox -s evaluate``): accuracy with Wilson and normal
    CIs, per-class recall, macro-F1, the confusion matrix and the label order."""
    y_true, y_pred = np.asarray(y_true), np.asarray(y_pred)
    cm = confusion_matrix(y_true, y_pred, len(labels))
    out: dict[str, Any] = dict(accuracy_summary(y_true == y_pred))
    out["per_class_recall"] = {name: float(r) for name, r in zip(labels, per_class_recall(cm))}
    out["macro_f1"] = macro_f1(cm)
    out["confusion"] = cm.tolist()
    out["labels"] = list(labels)
    return out


@dataclass(frozen=True)
class PairedTest:
    n: int
    b: int  # model A right, model B wrong
    c: int  # model A wrong, model B right
    diff: float  # acc(B) - acc(A)
    diff_ci95: tuple[float, float]
    diff_ci98: tuple[float, float]
    p_value: float  # exact two-sided McNemar (binomial on the b + c discordant pairs)

    def to_dict(self) -> dict[str, float | int]:
        return {
            "n": self.n, "a_only": self.b, "b_only": self.c, "diff": self.diff,
            "diff_ci95_low": self.diff_ci95[0], "diff_ci95_high": self.diff_ci95[1],
            "diff_ci98_low": self.diff_ci98[0], "diff_ci98_high": self.diff_ci98[1],
            "mcnemar_p": self.p_value,
        }


def paired_test(correct_a: np.ndarray, correct_b: np.ndarray) -> PairedTest:
    """Paired comparison of two classifiers on the same n items (A = reference, B = candidate).

    The difference CI is the Wald interval for paired proportions: var = (b + c - (b - c)^2 / n) / n^2.
    """
    a = np.asarray(correct_a, dtype=bool)
    b_ = np.asarray(correct_b, dtype=bool)
    if a.shape != b_.shape:
        raise ValueError(f"paired test needs equal-length vectors, got {a.shape} and {b_.shape}")
    n = int(a.size)
    b = int(np.sum(a & ~b_))
    c = int(np.sum(~a & b_))
    diff = (c - b) / n
    var = max((b + c) - (b - c) ** 2 / n, 0.0) / (n * n)
    se = math.sqrt(var)
    p = 1.0 if b + c == 0 else float(_st.binomtest(min(b, c), b + c, 0.5, alternative="two-sided").pvalue)
    return PairedTest(n, b, c, diff, (diff - Z95 * se, diff + Z95 * se), (diff - Z98 * se, diff + Z98 * se), p)


# ---------------------------------------------------------------------------------------------------------- added
def per_class_recall_ci(cm: np.ndarray, z: float = Z98) -> list[dict[str, float | int]]:
    """Per true class: n (support), recall and its Wilson interval at ``z`` (NaN bounds for an empty class)."""
    cm = np.asarray(cm)
    out = []
    for i in range(cm.shape[0]):
        n, k = int(cm[i].sum()), int(cm[i, i])
        lo, hi = wilson_ci(k, n, z) if n > 0 else (float("nan"), float("nan"))
        out.append({"n": n, "correct": k, "recall": k / n if n else float("nan"), "ci_low": lo, "ci_high": hi})
    return out


def latency_summary(samples_ms: np.ndarray, round_runs: Sequence[int] | None = None) -> dict[str, float | int]:
    """Median, p95, p99, mean, min, max of timings (ms) and a distribution-free 95 % CI of the p95.

    The p95's interval comes from ``scipy.stats.quantile_test`` (order statistics, exact binomial), so
    ``p95_ci95_high / p95 - 1`` says whether the run count was enough for a stable p95. It treats the runs as
    independent, which a drifting host makes them not: ``round_runs`` (the run count of each interleaved round, in
    order, summing to the sample count) adds ``p95_round_ci95_{low,high}_ms``, a 95 % percentile bootstrap that
    resamples whole rounds (:func:`round_bootstrap_p95_ci`), so the between-round variance is in the interval.
    """
    x = np.asarray(samples_ms, dtype=float)
    if x.size < 20:
        raise ValueError(f"need >= 20 timings for a p95, got {x.size}")
    p50, p95, p99 = (float(v) for v in np.percentile(x, [50, 95, 99]))
    ci = _st.quantile_test(x, q=p95, p=0.95).confidence_interval(0.95)
    lo = float(ci.low) if np.isfinite(ci.low) else float(x.min())
    hi = float(ci.high) if np.isfinite(ci.high) else float(x.max())
    out = {"runs": int(x.size), "median_ms": p50, "p95_ms": p95, "p99_ms": p99, "mean_ms": float(x.mean()),
           "min_ms": float(x.min()), "max_ms": float(x.max()), "p95_ci95_low_ms": lo, "p95_ci95_high_ms": hi,
           "p95_rel_halfwidth": (hi - lo) / (2 * p95) if p95 > 0 else float("nan")}
    if round_runs is not None and len(round_runs) > 1:
        out["p95_round_ci95_low_ms"], out["p95_round_ci95_high_ms"] = round_bootstrap_p95_ci(x, round_runs)
    return out


def round_bootstrap_p95_ci(samples_ms: np.ndarray, round_runs: Sequence[int], n_resamples: int = 2000,
                           seed: int = 0) -> tuple[float, float]:
    """95 % CI of the p95 of ``samples_ms`` timed in interleaved rounds of ``round_runs[i]`` runs each: a cluster
    bootstrap (``scipy.stats.bootstrap``, percentile method) that draws whole rounds with replacement and takes the
    p95 of their pooled runs. Runs within a round share its host state (clock, neighbours' load, cache), so the
    rounds, not the runs, are the independent draws; with few rounds the interval is wide, as it should be."""
    x = np.asarray(samples_ms, dtype=float)
    sizes = [int(n) for n in round_runs]
    if len(sizes) < 2 or min(sizes) < 1 or sum(sizes) != x.size:
        raise ValueError(f"round_runs must be >= 2 positive run counts summing to the {x.size} samples, got {sizes}")
    parts = np.split(x, np.cumsum(sizes)[:-1])

    def p95_of(idx: np.ndarray) -> float:
        return float(np.percentile(np.concatenate([parts[int(i)] for i in idx]), 95))

    res = _st.bootstrap((np.arange(len(parts)),), p95_of, vectorized=False, n_resamples=n_resamples,
                        method="percentile", confidence_level=0.95, rng=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)
