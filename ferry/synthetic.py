"""The embedded default data set: procedurally drawn 48×48 faces with 7 distinguishable expressions.

Used when no FER2013 is configured, so the main job runs end to end on a fresh machine in minutes. It is NOT
FER2013: accuracy on it says nothing about real faces. Written in the Kaggle layout (train|test/<class>/...), so
every stage reads it through the same code path as the real data.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

import cv2
import numpy as np

from ferry.io import write_bytes_atomic
from ferry_robot import LABELS

log = logging.getLogger(__name__)

DEFAULT_DIR = Path(os.environ.get("FERRY_EMBEDDED_DIR", "artifacts/embedded_fer2013"))
BANNER = (
    "\n" + "!" * 100 + "\n"
    "!! NO DATASET CONFIGURED: running on ferry's EMBEDDED DEFAULT (procedurally drawn faces, not FER2013).\n"
    "!! Accuracy figures from this run say nothing about real faces. To use FER2013, set\n"
    "!!     FER2013_DIR=/path/to/fer2013   (Kaggle layout train|test/<class>/*.jpg, or the fer2013.csv)\n"
    "!! or pass --data / data.source in the recipe.\n" + "!" * 100
)

# expression -> (brow tilt, brow height, eye openness, mouth curve, mouth open, asymmetry)
_EXPR = {
    "angry": (-0.9, -0.25, 0.55, -0.2, 0.0, 0.0),
    "disgust": (-0.4, -0.15, 0.45, -0.35, 0.15, 0.9),
    "fear": (0.7, 0.45, 1.35, -0.1, 0.45, 0.0),
    "happy": (0.0, 0.05, 0.8, 0.95, 0.1, 0.0),
    "sad": (0.9, 0.0, 0.7, -0.85, 0.0, 0.0),
    "surprise": (0.0, 0.8, 1.5, 0.0, 1.0, 0.0),
    "neutral": (0.0, 0.0, 0.9, 0.0, 0.0, 0.0),
}


def draw_face(label: int, rng: np.random.Generator, size: int = 48) -> np.ndarray:
    """One uint8 (size, size) face for class ``label`` with random pose, lighting and noise."""
    S = size * 4  # draw large, downscale: anti-aliasing for free
    bg = int(rng.integers(20, 120))
    img = np.full((S, S), bg, np.uint8)
    cx = S / 2 + rng.normal(0, S * 0.03)
    cy = S / 2 + rng.normal(0, S * 0.03)
    r = S * rng.uniform(0.36, 0.44)
    skin = int(rng.integers(130, 230))
    cv2.ellipse(img, (int(cx), int(cy)), (int(r * 0.82), int(r)), 0, 0, 360, skin, -1, cv2.LINE_AA)
    tilt, brow_h, eye_open, curve, mouth_open, asym = (
        v + rng.normal(0, 0.08) for v in _EXPR[LABELS[label]])
    dark = max(0, skin - int(rng.integers(90, 130)))
    th = max(2, int(S * 0.025))
    for side in (-1, 1):
        ex, ey = cx + side * r * 0.36, cy - r * 0.18
        cv2.ellipse(img, (int(ex), int(ey)), (int(r * 0.13), max(1, int(r * 0.07 * eye_open))), 0, 0, 360, dark,
                    -1, cv2.LINE_AA)
        by = ey - r * (0.2 + 0.15 * brow_h)
        inner, outer = ex - side * r * 0.14, ex + side * r * 0.16
        dy = r * 0.1 * tilt
        cv2.line(img, (int(inner), int(by - dy)), (int(outer), int(by + dy)), dark, th + 1, cv2.LINE_AA)
    my = cy + r * 0.45
    w = r * 0.34
    pts = []
    for t in np.linspace(-1, 1, 24):
        x = cx + t * w
        y = my + curve * r * 0.16 * (1 - t * t) + asym * r * 0.08 * t
        pts.append((x, y))
    top = np.array(pts, np.int32)
    if mouth_open > 0.2:
        bottom = np.array([(x, y + mouth_open * r * 0.22 * (1 - ((x - cx) / w) ** 2)) for x, y in pts], np.int32)
        cv2.fillPoly(img, [np.concatenate([top, bottom[::-1]])], dark, cv2.LINE_AA)
    else:
        cv2.polylines(img, [top], False, dark, th, cv2.LINE_AA)
    angle = rng.normal(0, 6)
    m = cv2.getRotationMatrix2D((S / 2, S / 2), angle, 1.0)
    img = cv2.warpAffine(img, m, (S, S), borderMode=cv2.BORDER_REPLICATE)
    img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA).astype(np.float32)
    gain, bias = rng.uniform(0.7, 1.2), rng.normal(0, 12)
    img = img * gain + bias + rng.normal(0, rng.uniform(2, 9), img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def generate(root: Path, train_per_class: int = 300, test_per_class: int = 60, seed: int = 2013) -> Path:
    """Write the embedded data set to ``root`` in the Kaggle layout; returns ``root``."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    for split, sub, n in (("Training", "train", train_per_class), ("PublicTest", "test", test_per_class)):
        for label, name in enumerate(LABELS):
            for i in range(n):
                ok, buf = cv2.imencode(".png", draw_face(label, rng))
                assert ok
                write_bytes_atomic(root / sub / name / f"{split}_{label}{i:05d}.png", buf.tobytes())
    (root / "DONE").write_text(f"seed={seed} train_per_class={train_per_class} test_per_class={test_per_class}\n")
    return root


def ensure_default(root: Path | None = None) -> Path:
    """The embedded data set's folder, generated on first use; logs a loud banner every time."""
    root = Path(root or DEFAULT_DIR)
    log.warning(BANNER)
    if not (root / "DONE").exists():
        generate(root)
        log.warning("embedded default written to %s", root)
    return root
