"""Face detection for the robot: OpenCV's Haar cascade, tuned for real time.

The cascade runs on a grayscale frame downscaled to ``detect_width`` pixels (640x480 -> 320x240 by default, about
4x fewer pixels); ``min_size`` is given in *original* frame pixels and converted. With ``every=k`` > 1 the cascade
runs on one frame in k and the faces found are followed in between by normalised template matching in a small
search window around each face (about 0.1 ms per face at the detection scale), so the frame rate is not bounded by
the cascade.

Boxes are ``(x, y, w, h)`` ints in original frame pixels. Python 3.8 compatible; numpy + opencv only.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import cv2
import numpy as np

log = logging.getLogger(__name__)

Box = Tuple[int, int, int, int]


class DetectorError(ValueError):
    """The detector cannot be built (names the setting, the observed value and what to try)."""


@dataclass(frozen=True)
class DetectConfig:
    cascade: str = "haarcascade_frontalface_default.xml"  # a file in cv2.data.haarcascades, or a path
    detect_width: int = 320  # downscale the frame to this width before the cascade (0: full resolution)
    scale_factor: float = 1.15  # cascade pyramid step (1.10: +3 % recall, +33 % time; docs/bench/robot.md)
    min_neighbors: int = 5  # cascade grouping threshold (higher: fewer false positives)
    min_size: int = 48  # smallest face side, in original frame pixels
    max_faces: int = 8  # keep the largest faces only
    every: int = 1  # run the cascade every k frames, template-track in between
    track_threshold: float = 0.6  # TM_CCOEFF_NORMED score under which a tracked face is dropped
    equalize: bool = True  # histogram-equalise the downscaled frame (robust to robot lighting)

    def __post_init__(self) -> None:
        errors = []
        if self.detect_width < 0:
            errors.append("detect_width must be >= 0 (0 = full resolution), got {}".format(self.detect_width))
        if not self.scale_factor > 1.0:
            errors.append("scale_factor must be > 1.0, got {}".format(self.scale_factor))
        if self.min_neighbors < 0:
            errors.append("min_neighbors must be >= 0, got {}".format(self.min_neighbors))
        if self.min_size < 1:
            errors.append("min_size must be >= 1 px, got {}".format(self.min_size))
        if self.max_faces < 1:
            errors.append("max_faces must be >= 1, got {}".format(self.max_faces))
        if self.every < 1:
            errors.append("every must be >= 1 (1 = detect on every frame), got {}".format(self.every))
        if not -1.0 <= self.track_threshold <= 1.0:
            errors.append("track_threshold must be in [-1, 1], got {}".format(self.track_threshold))
        if errors:
            raise DetectorError("; ".join(errors))


def cascade_path(name: str) -> str:
    """Resolve a cascade name against cv2.data.haarcascades (or accept an existing path)."""
    if os.path.isfile(name):
        return name
    path = os.path.join(cv2.data.haarcascades, name)
    if not os.path.isfile(path):
        have = sorted(f for f in os.listdir(cv2.data.haarcascades) if f.endswith(".xml"))
        raise DetectorError("no Haar cascade {!r} (looked in {}); available: {}".format(
            name, cv2.data.haarcascades, ", ".join(have)))
    return path


def to_gray(frame: np.ndarray) -> np.ndarray:
    """BGR / BGRA / gray uint8 frame -> gray uint8."""
    if frame.ndim == 2:
        return frame
    if frame.shape[2] == 1:
        return frame[:, :, 0]
    if frame.shape[2] == 4:
        return cv2.cvtColor(frame, cv2.COLOR_BGRA2GRAY)
    return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)


def iou(a: Sequence[float], b: Sequence[float]) -> float:
    """Intersection over union of two (x, y, w, h) boxes."""
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    ix = max(0.0, min(ax + aw, bx + bw) - max(ax, bx))
    iy = max(0.0, min(ay + ah, by + bh) - max(ay, by))
    inter = ix * iy
    union = aw * ah + bw * bh - inter
    return float(inter / union) if union > 0 else 0.0


def _suppress(boxes: List[Box], max_faces: int) -> List[Box]:
    """Largest first; drop a box that mostly lies inside a kept one (the cascade's nested duplicates)."""
    boxes = sorted(boxes, key=lambda b: b[2] * b[3], reverse=True)
    kept = []  # type: List[Box]
    for b in boxes:
        dup = False
        for k in kept:
            ix = max(0, min(b[0] + b[2], k[0] + k[2]) - max(b[0], k[0]))
            iy = max(0, min(b[1] + b[3], k[1] + k[3]) - max(b[1], k[1]))
            if ix * iy > 0.5 * b[2] * b[3]:
                dup = True
                break
        if not dup:
            kept.append(b)
        if len(kept) == max_faces:
            break
    return kept


class FaceDetector:
    """Haar face detector with optional template tracking between detections.

    ``detector(frame)`` returns the faces of this frame; call it on consecutive frames of one stream (it keeps the
    previous faces for tracking). ``reset()`` forgets them (a new stream)."""

    def __init__(self, cfg: Optional[DetectConfig] = None) -> None:
        self.cfg = cfg or DetectConfig()
        path = cascade_path(self.cfg.cascade)
        self._cascade = cv2.CascadeClassifier(path)
        if self._cascade.empty():
            raise DetectorError("cv2.CascadeClassifier could not load {}; the file is not a cascade".format(path))
        self._count = 0
        self._templates = []  # type: List[Tuple[np.ndarray, Tuple[int, int, int, int]]]  # (patch, small box)

    def reset(self) -> None:
        self._count = 0
        self._templates = []

    # ------------------------------------------------------------------ helpers
    def _small(self, gray: np.ndarray) -> Tuple[np.ndarray, float]:
        h, w = gray.shape[:2]
        dw = self.cfg.detect_width
        if dw and w > dw:
            f = dw / float(w)
            small = cv2.resize(gray, (dw, max(1, int(round(h * f)))), interpolation=cv2.INTER_AREA)
        else:
            f, small = 1.0, gray
        if self.cfg.equalize:
            small = cv2.equalizeHist(small)
        return small, f

    def _detect_small(self, small: np.ndarray, f: float) -> List[Tuple[int, int, int, int]]:
        m = max(1, int(round(self.cfg.min_size * f)))
        found = self._cascade.detectMultiScale(small, scaleFactor=self.cfg.scale_factor,
                                               minNeighbors=self.cfg.min_neighbors, minSize=(m, m))
        return [tuple(int(v) for v in b) for b in (found if len(found) else [])]  # type: ignore[misc]

    @staticmethod
    def _to_frame(b: Sequence[int], f: float, shape: Tuple[int, ...]) -> Box:
        x, y, w, h = (int(round(v / f)) for v in b)
        H, W = shape[:2]
        x, y = max(0, x), max(0, y)
        return (x, y, max(1, min(w, W - x)), max(1, min(h, H - y)))

    def _track(self, small: np.ndarray) -> List[Tuple[int, int, int, int]]:
        H, W = small.shape[:2]
        out = []
        templates = []
        for patch, (x, y, w, h) in self._templates:
            pad_x, pad_y = max(4, w // 2), max(4, h // 2)
            x0, y0 = max(0, x - pad_x), max(0, y - pad_y)
            x1, y1 = min(W, x + w + pad_x), min(H, y + h + pad_y)
            window = small[y0:y1, x0:x1]
            if window.shape[0] < h or window.shape[1] < w:
                continue
            res = cv2.matchTemplate(window, patch, cv2.TM_CCOEFF_NORMED)
            _, score, _, loc = cv2.minMaxLoc(res)
            if score < self.cfg.track_threshold:
                continue
            nb = (x0 + loc[0], y0 + loc[1], w, h)
            out.append(nb)
            templates.append((patch, nb))
        self._templates = templates
        return out

    # ------------------------------------------------------------------ API
    def detect(self, frame: np.ndarray) -> List[Box]:
        """Run the cascade on this frame (no tracking state is used or changed)."""
        gray = to_gray(frame)
        small, f = self._small(gray)
        boxes = [self._to_frame(b, f, gray.shape) for b in self._detect_small(small, f)]
        return _suppress(boxes, self.cfg.max_faces)

    def __call__(self, frame: np.ndarray) -> List[Box]:
        gray = to_gray(frame)
        small, f = self._small(gray)
        run_cascade = self._count % self.cfg.every == 0 or not self._templates
        self._count += 1
        if run_cascade:
            boxes_small = _suppress(self._detect_small(small, f), self.cfg.max_faces)
            if self.cfg.every > 1:
                self._templates = [(small[y:y + h, x:x + w].copy(), (x, y, w, h)) for x, y, w, h in boxes_small]
        else:
            boxes_small = self._track(small)
        return [self._to_frame(b, f, gray.shape) for b in boxes_small]
