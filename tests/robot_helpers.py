"""Shared helpers of the robot-runtime tests (tests/test_robot_*.py).

Kept out of conftest.py so the Python 3.8 session (``--noconftest``) runs the same tests with only numpy, opencv
and onnxruntime. FER2013 comes from ``FER2013_DIR``; tests that need real faces skip with a reason without it.
"""

from __future__ import annotations

import os
from typing import List, Tuple

import numpy as np
import pytest

from ferry_robot.compose import background, fer_dir, load_faces
from ferry_robot.detect import DetectConfig, FaceDetector, iou

HERE = os.path.dirname(os.path.abspath(__file__))
TINY_BUNDLE = os.path.join(HERE, "fixtures", "tiny_bundle")
NO_FER = "real FER2013 not available: set FER2013_DIR (CI: ../shared/data/fer2013)"


def fer_root() -> str:
    d = fer_dir()
    if d is None:
        pytest.skip(NO_FER)
    return d


_CACHE = {}


def fer_faces(per_class: int = 12) -> list:
    key = (fer_root(), per_class)
    if key not in _CACHE:
        _CACHE[key] = load_faces(key[0], "test", per_class=per_class, seed=1)
    return _CACHE[key]


# every placement the tests use: a face chosen here is found by the cascade at all of them
PLACES = [((200 + dx, 150), 140) for dx in range(0, 31, 2)] + [((300, 120), 144), ((430, 60), 140)]


def detectable_face() -> np.ndarray:
    """A FER2013 test crop the Haar cascade finds at every placement in PLACES (deterministic choice)."""
    if "face" in _CACHE:
        return _CACHE["face"]
    det = FaceDetector(DetectConfig())
    for crop, _label, _key in fer_faces():
        ok = True
        for xy, side in PLACES:
            frame, box = single_face_frame(crop, xy, side)
            found = det.detect(frame)
            if len(found) != 1 or iou(found[0], box) < 0.6:
                ok = False
                break
        if ok:
            _CACHE["face"] = crop
            return crop
    pytest.skip("no FER2013 test face was found by the cascade at every test placement")  # pragma: no cover


def single_face_frame(crop: np.ndarray, xy: Tuple[int, int], side: int = 140,
                      size: Tuple[int, int] = (480, 640), seed: int = 0) -> Tuple[np.ndarray, Tuple[int, int, int, int]]:
    import cv2

    frame = background(np.random.RandomState(seed), size)
    x, y = xy
    frame[y:y + side, x:x + side] = cv2.resize(crop, (side, side), interpolation=cv2.INTER_CUBIC)[:, :, None]
    return frame, (x, y, side, side)


def match(gt: List[Tuple[int, int, int, int]], found: List[Tuple[int, int, int, int]], thr: float = 0.3):
    """Greedy IoU matching: list of (gt index, found index, iou)."""
    pairs = sorted(((iou(g, f), gi, fi) for gi, g in enumerate(gt) for fi, f in enumerate(found)), reverse=True)
    used_g, used_f, out = set(), set(), []
    for s, gi, fi in pairs:
        if s < thr:
            break
        if gi in used_g or fi in used_f:
            continue
        used_g.add(gi)
        used_f.add(fi)
        out.append((gi, fi, s))
    return out
