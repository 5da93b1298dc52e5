"""Crop policy: a detector box -> the face crop the classifier sees.

FER2013 faces are tight 48x48 crops; a Haar box is framed differently (it is square, starts at the eyebrows and
cuts at the chin). The classifier was trained on FER2013 framing, so the crop taken from a Haar box is resized
(``margin``: fraction of the box side added on every side, negative shrinks) and moved (``shift_y``: fraction of the
box height the centre moves down) to look like a FER2013 crop. The defaults were chosen by measuring, on composed
multi-face frames with known face boxes, which Haar box -> FER box mapping closes the accuracy gap; see
``benchmarks/bench_robot.py --crop-policy`` and docs/bench/robot.md.

Parts of the crop outside the frame are filled by replicating the border, so a face at the frame edge keeps its
scale and centring instead of being squashed.

Alignment (``align=True``, needs a detector with landmarks: YuNet): the frame is rotated about the crop's centre by
the angle of the eye line (right eye -> left eye), so the eyes are level in the crop, before it is cut out — one
``cv2.warpAffine`` straight into the crop rectangle. Tilts under ``MIN_ANGLE`` degrees are not rotated (the crop is
then byte-identical to the unaligned one) and over ``MAX_ANGLE`` the landmarks are not trusted. Off by default until
``benchmarks/bench_robot.py --crop-policy`` measures that it helps (docs/bench/robot.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import cv2
import numpy as np

Box = Tuple[int, int, int, int]
MIN_ANGLE = 1.0  # degrees of eye-line tilt under which alignment leaves the crop as it is
MAX_ANGLE = 60.0  # degrees over which the landmarks are not trusted (no rotation)


def eye_angle(landmarks: Sequence[Sequence[float]]) -> float:
    """Degrees the eye line (landmark 0 = right eye, image left -> landmark 1 = left eye) is tilted; + = the image's
    right eye is lower (the face is turned clockwise on screen)."""
    (rx, ry), (lx, ly) = landmarks[0][:2], landmarks[1][:2]
    return math.degrees(math.atan2(float(ly) - float(ry), float(lx) - float(rx)))


@dataclass(frozen=True)
class CropPolicy:
    margin: float = 0.0  # fraction of the box side added on each side (negative: tighter)
    shift_y: float = 0.0  # fraction of the box height the crop centre moves down (negative: up)
    square: bool = True  # crop a square of the larger side
    align: bool = False  # rotate so the eye line is level (needs landmarks; measured in docs/bench/robot.md)

    def __post_init__(self) -> None:
        if not -0.4 <= self.margin <= 1.0:
            raise ValueError("margin must be in [-0.4, 1.0] (fraction of the box side per side), got {}".format(
                self.margin))
        if not -0.5 <= self.shift_y <= 0.5:
            raise ValueError("shift_y must be in [-0.5, 0.5] (fraction of the box height), got {}".format(
                self.shift_y))

    def region(self, box: Sequence[int]) -> Box:
        """The crop rectangle (x, y, w, h) for a detector box; may extend outside the frame."""
        x, y, w, h = (float(v) for v in box)
        if self.square:
            s = max(w, h)
            x, y, w, h = x + (w - s) / 2.0, y + (h - s) / 2.0, s, s
        cx, cy = x + w / 2.0, y + h / 2.0 + self.shift_y * h
        w2, h2 = w * (1.0 + 2.0 * self.margin), h * (1.0 + 2.0 * self.margin)
        x0, y0 = int(round(cx - w2 / 2.0)), int(round(cy - h2 / 2.0))
        return (x0, y0, max(1, int(round(w2))), max(1, int(round(h2))))

    def crop(self, gray: np.ndarray, box: Sequence[int],
             landmarks: Optional[Sequence[Sequence[float]]] = None) -> np.ndarray:
        """Cut the crop for ``box`` out of a gray uint8 frame (border-replicated where it leaves the frame); with
        ``align`` and the detector's ``landmarks``, rotated so the eyes are level."""
        x, y, w, h = self.region(box)
        H, W = gray.shape[:2]
        if self.align and landmarks is not None and len(landmarks) >= 2:
            angle = eye_angle(landmarks)
            if MIN_ANGLE <= abs(angle) <= MAX_ANGLE:
                m = cv2.getRotationMatrix2D((x + (w - 1) / 2.0, y + (h - 1) / 2.0), angle, 1.0)
                m[0, 2] -= x
                m[1, 2] -= y
                return cv2.warpAffine(gray, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        x0, y0, x1, y1 = max(0, x), max(0, y), min(W, x + w), min(H, y + h)
        if x1 <= x0 or y1 <= y0:
            raise ValueError("crop {} lies outside the {}x{} frame".format((x, y, w, h), W, H))
        patch = gray[y0:y1, x0:x1]
        top, left, bottom, right = y0 - y, x0 - x, (y + h) - y1, (x + w) - x1
        if top or left or bottom or right:
            patch = cv2.copyMakeBorder(patch, top, bottom, left, right, cv2.BORDER_REPLICATE)
        return patch
