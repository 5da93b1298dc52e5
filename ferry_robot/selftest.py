"""A release bundle proves itself by computing: reference faces with their expected scores, and a reference frame
with the detector's expected boxes, checked wherever a bundle is loaded (``load_bundle``: ``--check``, ``ship``'s
receiver, the ROS node, evaluation, the API).

The manifest's ``selftest`` block::

    "selftest": {"faces": {"file": "selftest_faces.png", "sha256": ..., "size_bytes": ..., "n": 8},
                 "scores": [[p_angry, ..., p_neutral], ...],   # the classifier's output per face, bundle TTA
                 "tolerance": 0.15, "max_label_changes": 1,
                 "frame": {"file": "selftest_frame.png", "sha256": ..., "size_bytes": ...},   # optional
                 "boxes": [[x, y, w, h], ...], "min_iou": 0.6}

The faces are stored side by side in one lossless PNG (``n`` faces of the model's input size). The check runs the
bundle's own classifier (its preprocessing and TTA) on them: every score must be finite, within ``tolerance`` of the
recorded one, and the top label may differ on at most ``max_label_changes`` faces (int8 kernels differ slightly
between ISAs: VNNI vs AVX2). The detector named by the manifest must find the recorded boxes on the frame (same
count, each matched at IoU >= ``min_iou``). A swapped model, a model file that is not ONNX, NaN or absurd
preprocessing values and a swapped detector all fail here, before a robot trusts the bundle.

Python 3.8 compatible; numpy + opencv + onnxruntime.
"""

from __future__ import annotations

import os
from typing import Any, Dict, List, Optional, Tuple

import cv2
import numpy as np

FACES_FILE = "selftest_faces.png"
FRAME_FILE = "selftest_frame.png"
TOLERANCE = 0.15
MAX_LABEL_CHANGES = 1
MIN_IOU = 0.6
_KEYS = {"faces", "scores", "tolerance", "max_label_changes", "frame", "boxes", "min_iou"}


def faces_to_png(faces: np.ndarray) -> bytes:
    """(n, h, w) uint8 faces -> one PNG (h, n*w)."""
    strip = np.concatenate(list(np.asarray(faces, np.uint8)), axis=1)
    ok, buf = cv2.imencode(".png", strip)
    if not ok:
        raise ValueError("cannot encode the self-test faces as PNG")
    return buf.tobytes()


def png_to_faces(path: str, n: int, size: Tuple[int, int]) -> np.ndarray:
    img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    h, w = size
    if img is None or img.shape != (h, n * w):
        raise ValueError("{}: expected a {}x{} PNG of {} faces, got {}".format(
            path, n * w, h, n, None if img is None else "{}x{}".format(img.shape[1], img.shape[0])))
    return np.stack([img[:, i * w:(i + 1) * w] for i in range(n)])


def _entry_problem(entry: Any, name: str, keys: Tuple[str, ...]) -> Optional[str]:
    """A file entry of the block: an object naming ``keys``, its file a bare name inside the bundle."""
    from ferry_robot.bundlepath import bare_name_problem

    if not isinstance(entry, dict) or not all(k in entry for k in keys):
        return "selftest.{} must name {}".format(name, ", ".join(keys))
    return bare_name_problem(entry["file"], "selftest.{}.file".format(name))


def shape_problems(block: Any) -> List[str]:
    """Form checks of a manifest's ``selftest`` block (the computing check is :func:`run`)."""
    if not isinstance(block, dict):
        return ["selftest must be an object, got {}".format(type(block).__name__)]
    problems = []
    unknown = sorted(set(block) - _KEYS)
    if unknown:
        problems.append("selftest has unknown keys {}; allowed: {}".format(unknown, sorted(_KEYS)))
    faces = block.get("faces")
    bad = _entry_problem(faces, "faces", ("file", "sha256", "size_bytes", "n"))
    if bad:
        problems.append(bad)
    else:
        scores = block.get("scores")
        if not (isinstance(scores, list) and len(scores) == faces["n"] and
                all(isinstance(r, list) and all(isinstance(v, (int, float)) for v in r) for r in scores)):
            problems.append("selftest.scores must hold one list of numbers per face ({})".format(faces.get("n")))
    for k, lo, hi in (("tolerance", 0.0, 1.0), ("min_iou", 0.0, 1.0)):
        v = block.get(k, 0.5)
        if not (isinstance(v, (int, float)) and lo < v <= hi):
            problems.append("selftest.{} must be in ({}, {}], got {!r}".format(k, lo, hi, v))
    frame = block.get("frame")
    if frame is not None:
        bad = _entry_problem(frame, "frame", ("file", "sha256", "size_bytes"))
        if bad:
            problems.append(bad)
        boxes = block.get("boxes")
        if not (isinstance(boxes, list) and all(isinstance(b, list) and len(b) == 4 for b in boxes)):
            problems.append("selftest.boxes must be a list of [x, y, w, h]")
    return problems


def files(block: Dict[str, Any]) -> List[Dict[str, Any]]:
    """The file entries (file, sha256, size_bytes) the block names."""
    return [block["faces"]] + ([block["frame"]] if block.get("frame") else [])


def classifier_scores(bundle: Any, faces: np.ndarray) -> np.ndarray:
    from ferry_robot.classifier import Classifier

    clf = Classifier.from_bundle(bundle, threads=1)
    return clf.classify(np.stack([bundle.preprocess.resize(f) for f in faces]))


def detector_boxes(bundle: Any, frame: np.ndarray) -> List[List[int]]:
    from ferry_robot.detect import make_detector
    from ferry_robot.pipeline import detect_config

    det = make_detector(detect_config(bundle))
    return [[int(v) for v in d.box] for d in det(frame)] if det.name == "yunet" else []


def record(bundle: Any, faces: np.ndarray, frame: Optional[np.ndarray]) -> Dict[str, Any]:
    """The block's computed part for a bundle being written: the scores (and boxes) this runtime gives."""
    out = {"scores": [[round(float(v), 6) for v in r] for r in classifier_scores(bundle, faces)],
           "tolerance": TOLERANCE, "max_label_changes": MAX_LABEL_CHANGES}  # type: Dict[str, Any]
    if frame is not None:
        out["boxes"] = detector_boxes(bundle, frame)
        out["min_iou"] = MIN_IOU
    return out


def run(bundle: Any) -> List[str]:
    """Problems found by recomputing the bundle's self-test (empty: it proves itself)."""
    block = bundle.manifest["selftest"]
    root = bundle.root
    n = int(block["faces"]["n"])
    try:
        faces = png_to_faces(os.path.join(root, block["faces"]["file"]), n, bundle.preprocess.size)
        got = classifier_scores(bundle, faces)
    except Exception as e:  # ClassifierError, ValueError, onnxruntime's own
        return ["self-test: the classifier cannot run on the reference faces ({})".format(
            str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__)]
    want = np.asarray(block["scores"], np.float32)
    problems = []
    if got.shape != want.shape:
        return ["self-test: the classifier gives scores of shape {}, the manifest recorded {}".format(
            list(got.shape), list(want.shape))]
    if not np.all(np.isfinite(got)):
        return ["self-test: the classifier gives non-finite scores on the reference faces (check input.mean, "
                "input.std and input.scale)"]
    diff = float(np.abs(got - want).max())
    changes = int((got.argmax(1) != want.argmax(1)).sum())
    tol = float(block.get("tolerance", TOLERANCE))
    if diff > tol or changes > int(block.get("max_label_changes", MAX_LABEL_CHANGES)):
        problems.append("self-test: the classifier's scores on the {} reference faces differ from the recorded ones "
                        "(max |Δ| {:.3f}, tolerance {:.3f}; top label changed on {} faces) — the model, its "
                        "preprocessing or TTA is not the one this bundle was measured with".format(n, diff, tol,
                                                                                                   changes))
    if block.get("frame"):
        from ferry_robot.detect import iou, yunet_support

        if bundle.detector is not None and yunet_support() is None:
            frame = cv2.imread(os.path.join(root, block["frame"]["file"]), cv2.IMREAD_COLOR)
            if frame is None:
                return problems + ["self-test: the reference frame {} cannot be decoded".format(block["frame"]["file"])]
            try:
                boxes = detector_boxes(bundle, frame)
            except Exception as e:
                return problems + ["self-test: the detector cannot run on the reference frame ({})".format(
                    str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__)]
            ref = block["boxes"]
            thr = float(block.get("min_iou", MIN_IOU))
            matched = sum(1 for r in ref if any(iou(r, b) >= thr for b in boxes))
            if len(boxes) != len(ref) or matched != len(ref):
                problems.append("self-test: the detector finds {} faces on the reference frame, {} of the {} "
                                "recorded boxes at IoU >= {:.2f} — the detector file or its settings are not the "
                                "ones this bundle was checked with".format(len(boxes), matched, len(ref), thr))
    return problems
