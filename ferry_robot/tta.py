"""Test-time augmentation (TTA): the views of a batch of resized faces and how their outputs merge.

Part of the preprocessing contract: evaluation, the teacher-logit cache and the robot's classifier all call
these two functions, so a model released "with flip TTA" is run on the robot exactly as it was measured.

- ``none``: the face itself (1 view).
- ``flip``: the face and its horizontal mirror (2 views).
- ``tencrop``: four corner crops and the centre crop of ``crop`` x the side, each resized back to the model's
  size, and the mirror of each (10 views) — the classic FER2013 ten-crop test, fed to a fixed-size model.

Outputs of the views are merged by the mean of the logits (``merge``). Python 3.8 compatible, numpy + opencv.
"""

from __future__ import annotations

from typing import Tuple

import cv2
import numpy as np

MODES = ("none", "flip", "tencrop")
N_VIEWS = {"none": 1, "flip": 2, "tencrop": 10}
TENCROP_FRACTION = 0.9  # 43 of 48 px
MERGE = "mean of the logits over the views"


class TTAError(ValueError):
    """An unknown TTA mode or a batch of the wrong shape."""


def check_mode(mode: str) -> str:
    if mode not in MODES:
        raise TTAError("tta must be one of {}, got {!r}".format(list(MODES), mode))
    return mode


def _crop_boxes(h: int, w: int, frac: float) -> Tuple[Tuple[int, int, int, int], ...]:
    ch, cw = max(1, int(round(h * frac))), max(1, int(round(w * frac)))
    y1, x1 = h - ch, w - cw
    cy, cx = (h - ch) // 2, (w - cw) // 2
    return ((0, 0, ch, cw), (0, x1, ch, cw), (y1, 0, ch, cw), (y1, x1, ch, cw), (cy, cx, ch, cw))


def views(pixels: np.ndarray, mode: str, interpolation: int = cv2.INTER_AREA) -> np.ndarray:
    """Resized faces (N, h, w) -> (V, N, h, w), same dtype; view 0 is always the face itself (for 'tencrop' the
    first view is the top-left crop: no identity view)."""
    check_mode(mode)
    x = np.asarray(pixels)
    if x.ndim != 3:
        raise TTAError("views expects (N, h, w) faces, got shape {}".format(x.shape))
    if mode == "none":
        return x[None]
    if mode == "flip":
        return np.stack([x, x[:, :, ::-1]])
    n, h, w = x.shape
    out = np.empty((10, n, h, w), dtype=x.dtype)
    for v, (y0, x0, ch, cw) in enumerate(_crop_boxes(h, w, TENCROP_FRACTION)):
        for i in range(n):
            out[v, i] = cv2.resize(np.ascontiguousarray(x[i, y0:y0 + ch, x0:x0 + cw]), (w, h),
                                   interpolation=interpolation)
    out[5:] = out[:5, :, :, ::-1]
    return out


def merge(outputs: np.ndarray, n_views: int) -> np.ndarray:
    """(V * N, K) outputs of the stacked views (view-major, as ``views(...).reshape(-1, h, w)``) -> (N, K)."""
    y = np.asarray(outputs, dtype=np.float32)
    if y.ndim != 2 or y.shape[0] % n_views:
        raise TTAError("merge expects (V*N, K) with V={}, got shape {}".format(n_views, y.shape))
    return y.reshape(n_views, -1, y.shape[1]).mean(axis=0)
