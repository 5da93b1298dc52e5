"""Composed multi-face frames: real face crops pasted into a camera-sized frame with known boxes.

Used by the tests, the frame benchmark and the crop-policy measurement: a FER2013 crop (48x48 gray) is upscaled
to a plausible on-camera face size and pasted, without overlap, onto a cluttered low-frequency background, so the
Haar detector has to find it and the crop policy has to recover FER2013 framing from the Haar box. FER2013 is read
from the folder named by ``FER2013_DIR`` (``<dir>/<split>/<class>/*.jpg``); nothing is copied anywhere.
"""

from __future__ import annotations

import os
from typing import List, Optional, Sequence, Tuple

import cv2
import numpy as np

from ferry_robot import LABELS

Box = Tuple[int, int, int, int]
Face = Tuple[np.ndarray, int, str]  # (gray uint8 crop, label index, relative path)


def fer_dir() -> Optional[str]:
    """The FER2013 folder from ``FER2013_DIR``, or None when unset or missing."""
    d = os.environ.get("FER2013_DIR", "")
    return d if d and os.path.isdir(d) else None


def load_faces(root: str, split: str = "test", per_class: Optional[int] = None, seed: int = 0) -> List[Face]:
    """FER2013 image-folder crops: up to ``per_class`` per emotion (all when None), deterministic order."""
    rng = np.random.RandomState(seed)
    out = []  # type: List[Face]
    for idx, name in enumerate(LABELS):
        folder = os.path.join(root, split, name)
        if not os.path.isdir(folder):
            continue
        files = sorted(f for f in os.listdir(folder) if f.lower().endswith((".jpg", ".jpeg", ".png")))
        if per_class is not None and len(files) > per_class:
            files = [files[i] for i in sorted(rng.choice(len(files), per_class, replace=False))]
        for f in files:
            img = cv2.imread(os.path.join(folder, f), cv2.IMREAD_GRAYSCALE)
            if img is not None and img.std() > 1.0:  # skip the blank images FER2013 contains
                out.append((img, idx, "{}/{}/{}".format(split, name, f)))
    return out


def background(rng: np.random.RandomState, size: Tuple[int, int] = (480, 640)) -> np.ndarray:
    """A BGR uint8 background: smooth noise, a lighting gradient and a few flat 'furniture' blocks."""
    h, w = size
    low = rng.rand(6, 8, 3).astype(np.float32)
    img = cv2.resize(low, (w, h), interpolation=cv2.INTER_CUBIC) * 120 + 60
    grad = np.linspace(-25, 25, w, dtype=np.float32)[None, :, None]
    img = img + grad
    for _ in range(rng.randint(2, 5)):
        x0, y0 = rng.randint(0, w - 40), rng.randint(0, h - 40)
        x1, y1 = min(w, x0 + rng.randint(40, 200)), min(h, y0 + rng.randint(40, 200))
        img[y0:y1, x0:x1] = rng.randint(30, 220, size=3)
    img += rng.randn(h, w, 3).astype(np.float32) * 4
    return np.clip(img, 0, 255).astype(np.uint8)


def rotate_face(face: np.ndarray, angle: float) -> Tuple[np.ndarray, np.ndarray]:
    """A square gray face rotated by ``angle`` degrees (counter-clockwise on screen) about its centre, and the mask
    of the pixels the rotated face covers inside the same square (its corners are the background's)."""
    s = face.shape[0]
    m = cv2.getRotationMatrix2D(((s - 1) / 2.0, (s - 1) / 2.0), float(angle), 1.0)
    out = cv2.warpAffine(face, m, (s, s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    mask = cv2.warpAffine(np.full((s, s), 255, np.uint8), m, (s, s), flags=cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out, mask > 0


def compose_frame(crops: Sequence[np.ndarray], rng: np.random.RandomState, size: Tuple[int, int] = (480, 640),
                  side: Tuple[int, int] = (100, 150), tries: int = 200, angles: Optional[Sequence[float]] = None
                  ) -> Tuple[np.ndarray, List[Box]]:
    """Paste gray crops (upscaled to a side in ``side``) without overlap; returns (BGR frame, boxes in order).

    ``angles`` (degrees, one per crop, + = counter-clockwise on screen) rotates each face inside its square before
    it is pasted (the square's corners keep the background); the box is the square. Raises ValueError when the
    faces do not fit (too many or too large for the frame)."""
    frame = background(rng, size)
    h, w = size
    boxes = []  # type: List[Box]
    for k, crop in enumerate(crops):
        for _ in range(tries):
            s = int(rng.randint(side[0], side[1] + 1))
            x, y = int(rng.randint(0, w - s + 1)), int(rng.randint(0, h - s + 1))
            gap = 12
            if all(x + s + gap <= bx or bx + bs + gap <= x or y + s + gap <= by or by + bs + gap <= y
                   for bx, by, bs, _ in boxes):
                face = cv2.resize(crop, (s, s), interpolation=cv2.INTER_CUBIC)
                if angles is not None and angles[k]:
                    face, mask = rotate_face(face, angles[k])
                    region = frame[y:y + s, x:x + s]
                    region[mask] = face[mask][:, None]
                else:
                    frame[y:y + s, x:x + s] = face[:, :, None]
                boxes.append((x, y, s, s))
                break
        else:
            raise ValueError("could not place {} faces of side {} in a {}x{} frame".format(len(crops), side, w, h))
    return frame, boxes
