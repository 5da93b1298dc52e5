"""Shared helpers of the robot-runtime tests (tests/ferry_robot/test_*.py).

Kept out of conftest.py so the Python 3.8 session (``--noconftest``) runs the same tests with only numpy, opencv
and onnxruntime. FER2013 comes from ``FER2013_DIR``; tests that need real faces skip with a reason without it.
"""

from __future__ import annotations

import os
from typing import List, Tuple

import numpy as np
import pytest

from ferry_robot.compose import background, fer_dir, load_faces
from ferry_robot.detect import DetectConfig, HaarDetector, iou, yunet_support

HERE = os.path.dirname(os.path.abspath(__file__))
FIXTURES = os.path.join(os.path.dirname(HERE), "fixtures")
TINY_BUNDLE = os.path.join(FIXTURES, "tiny_bundle")
GRACE = os.path.join(FIXTURES, "grace_hopper.jpg")  # matplotlib's sample photograph (public domain)
GRACE_BOX = (183, 120, 170, 213)  # her face in GRACE (YuNet's box, checked by eye: brow to chin, ear to ear)
NO_FER = "real FER2013 not available: set FER2013_DIR (CI: ../shared/data/fer2013)"


def grace() -> np.ndarray:
    import cv2

    img = cv2.imread(GRACE)
    assert img is not None and img.shape == (600, 512, 3), GRACE
    return img


def need_yunet() -> None:
    reason = yunet_support()
    if reason is not None:
        pytest.skip(reason)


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
    det = HaarDetector(DetectConfig(detector="haar"))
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


def make_bundle(root, edit=None, detector: bool = False, model_bytes: bytes = None) -> str:
    """A copy of the tiny bundle under ``root`` (a folder that must not exist yet), optionally with the vendored
    YuNet file + licence + a ``detector`` block, other model bytes (size and sha256 fixed up) and ``edit(manifest)``
    applied last. Returns the folder."""
    import hashlib
    import json
    import shutil

    from ferry_robot.detect import MODELS_DIR, YUNET_FILE, YUNET_SHA256

    root = str(root)
    shutil.copytree(TINY_BUNDLE, root)
    mpath = os.path.join(root, "manifest.json")
    with open(mpath) as f:
        m = json.load(f)
    if model_bytes is not None:
        with open(os.path.join(root, "model.onnx"), "wb") as f:
            f.write(model_bytes)
        m["model"].update(sha256=hashlib.sha256(model_bytes).hexdigest(), size_bytes=len(model_bytes))
    if detector:
        shutil.copyfile(os.path.join(MODELS_DIR, YUNET_FILE), os.path.join(root, YUNET_FILE))
        lic = YUNET_FILE.rsplit(".", 1)[0] + ".LICENSE"
        shutil.copyfile(os.path.join(MODELS_DIR, "LICENSE"), os.path.join(root, lic))
        m["detector"] = {"name": "yunet", "file": YUNET_FILE, "sha256": YUNET_SHA256,
                         "size_bytes": os.path.getsize(os.path.join(MODELS_DIR, YUNET_FILE)), "license_file": lic,
                         "input_width": 320, "score_threshold": 0.6, "nms_threshold": 0.3, "top_k": 50,
                         "min_size": 48}
    if edit is not None:
        edit(m)
    with open(mpath, "w") as f:
        json.dump(m, f, indent=2)
    return root
