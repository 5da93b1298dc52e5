"""Face detection for the robot: YuNet (default) or OpenCV's Haar cascade (the paper's baseline), one interface.

Both detectors implement :class:`FaceDetector`:

- ``faces(frame)`` runs the detector once and returns :class:`Detection` records (box in *original* frame pixels,
  score, and for YuNet the five landmarks: right eye, left eye, nose tip, right and left mouth corner — "right" is
  the person's right, the image's left), largest face first, at most ``max_faces``;
- ``detect(frame)`` is the same as boxes only;
- ``detector(frame)`` is the streaming call: with ``every=k`` > 1 the detector runs on one frame in k and the faces
  found are followed in between by normalised template matching in a small search window around each face (about
  0.1 ms per face on a 320 px wide gray frame), so the frame rate is not bounded by detection; ``reset()`` forgets
  the faces (a new stream).

YuNet (``cv2.FaceDetectorYN``, OpenCV >= 4.8; the model file is vendored in ``ferry_robot/models/`` with its licence
and provenance and checked against :data:`YUNET_SHA256`, or named by the release manifest's ``detector`` block)
runs on the BGR frame downscaled to ``detect_width`` (default 320: VGA at half resolution). Haar runs on a
grayscale, histogram-equalised frame downscaled to ``detect_width`` (default 320). ``min_size`` is in original frame
pixels. :func:`make_detector` builds the configured one and falls back to Haar, with a warning that says why, where
this OpenCV has no usable ``FaceDetectorYN``.

Python 3.8 compatible; numpy + opencv only.
"""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass, replace
from typing import List, NamedTuple, Optional, Sequence, Tuple

import cv2
import numpy as np

log = logging.getLogger(__name__)

Box = Tuple[int, int, int, int]
Point = Tuple[float, float]

DETECTORS = ("yunet", "haar")
MODELS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "models")
YUNET_FILE = "face_detection_yunet_2023mar.onnx"
YUNET_SHA256 = "8f2383e4dd3cfbb4553ea8718107fc0423210dc964f9f4280604804ed2552fa4"
# YuNet at 320 px found 94 % of 48 composed FER2013 faces vs 96 % at 640 (score 0.6, no false positive) for 6 vs 24 ms
# single-thread CPU per frame; benchmarks/bench_robot.py --detectors sweeps the width (docs/bench/robot.md)
DEFAULT_WIDTH = {"yunet": 320, "haar": 320}
TRACK_WIDTH = 320  # template tracking runs on a gray frame of this width, whichever detector found the faces


class DetectorError(ValueError):
    """The detector cannot be built (names the setting or file, the observed value and what to try)."""


class Detection(NamedTuple):
    box: Box  # (x, y, w, h) ints in original frame pixels
    score: float = 1.0  # YuNet's confidence; 1.0 for Haar; the template match score for a tracked face
    landmarks: Optional[Tuple[Point, ...]] = None  # YuNet: 5 (x, y) in frame pixels; None for Haar


@dataclass(frozen=True)
class DetectConfig:
    detector: str = "yunet"  # "yunet" (cv2.FaceDetectorYN) | "haar" (the paper's cascade)
    detect_width: Optional[int] = None  # downscale frames wider than this before detecting (None: 320 for both
    #                                     detectors; 0: full resolution)
    min_size: int = 48  # smallest face side, in original frame pixels
    max_faces: int = 8  # keep the largest faces only
    every: int = 1  # detect every k frames, template-track in between
    track_threshold: float = 0.6  # TM_CCOEFF_NORMED score under which a tracked face is dropped
    # Haar
    cascade: str = "haarcascade_frontalface_default.xml"  # a file in cv2.data.haarcascades, or a path
    scale_factor: float = 1.15  # cascade pyramid step (1.10: +3 % recall, +33 % time; docs/bench/robot.md)
    min_neighbors: int = 5  # cascade grouping threshold (higher: fewer false positives)
    equalize: bool = True  # histogram-equalise the downscaled frame (robust to robot lighting)
    # YuNet
    yunet_model: str = ""  # path of the ONNX file ("": the vendored ferry_robot/models/ copy)
    yunet_sha256: str = YUNET_SHA256  # checked at load ("": not checked, for a user's own file)
    score_threshold: float = 0.6  # YuNet face score threshold
    nms_threshold: float = 0.3  # YuNet non-maximum suppression IoU
    top_k: int = 50  # YuNet candidates kept before NMS

    def __post_init__(self) -> None:
        errors = []
        if self.detector not in DETECTORS:
            errors.append("detector must be one of {}, got {!r}".format(list(DETECTORS), self.detector))
        if self.detect_width is not None and self.detect_width < 0:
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
        if not 0.0 < self.score_threshold < 1.0:
            errors.append("score_threshold must be in (0, 1), got {}".format(self.score_threshold))
        if not 0.0 < self.nms_threshold < 1.0:
            errors.append("nms_threshold must be in (0, 1), got {}".format(self.nms_threshold))
        if self.top_k < 1:
            errors.append("top_k must be >= 1, got {}".format(self.top_k))
        if errors:
            raise DetectorError("; ".join(errors))

    @property
    def width(self) -> int:
        """The detection width in use (0: full resolution)."""
        return DEFAULT_WIDTH[self.detector] if self.detect_width is None else int(self.detect_width)

    @property
    def yunet_path(self) -> str:
        return self.yunet_model or os.path.join(MODELS_DIR, YUNET_FILE)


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


def to_bgr(frame: np.ndarray) -> np.ndarray:
    """BGR / BGRA / gray uint8 frame -> BGR uint8 (YuNet needs three channels)."""
    if frame.ndim == 2:
        return cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    if frame.shape[2] == 1:
        return cv2.cvtColor(frame[:, :, 0], cv2.COLOR_GRAY2BGR)
    if frame.shape[2] == 4:
        return cv2.cvtColor(frame, cv2.COLOR_BGRA2BGR)
    return frame


def iou(a: Sequence[float], b: Sequence[float]) -> float:
    """Intersection over union of two (x, y, w, h) boxes."""
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    ix = max(0.0, min(ax + aw, bx + bw) - max(ax, bx))
    iy = max(0.0, min(ay + ah, by + bh) - max(ay, by))
    inter = ix * iy
    union = aw * ah + bw * bh - inter
    return float(inter / union) if union > 0 else 0.0


def sha256_of(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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


def _downscale(img: np.ndarray, width: int) -> Tuple[np.ndarray, float]:
    """(image scaled to ``width`` if it is wider, factor small/original)."""
    h, w = img.shape[:2]
    if width and w > width:
        f = width / float(w)
        return cv2.resize(img, (width, max(1, int(round(h * f)))), interpolation=cv2.INTER_AREA), f
    return img, 1.0


def _clip_box(x: float, y: float, w: float, h: float, shape: Tuple[int, ...]) -> Optional[Box]:
    """Round and clip a box to the frame; None when nothing of it is inside."""
    H, W = shape[:2]
    x0, y0 = max(0, int(round(x))), max(0, int(round(y)))
    x1, y1 = min(W, int(round(x + w))), min(H, int(round(y + h)))
    if x1 <= x0 or y1 <= y0:
        return None
    return (x0, y0, x1 - x0, y1 - y0)


class FaceDetector(object):
    """The one detector interface (see the module doc). Subclasses implement :meth:`faces`."""

    name = "base"

    def __init__(self, cfg: DetectConfig) -> None:
        self.cfg = cfg
        self._count = 0
        # (patch, (x, y) now at the tracking scale, the detection, (x, y) at the detection at the tracking scale)
        self._templates = []  # type: List[Tuple[np.ndarray, Tuple[int, int], Detection, Tuple[int, int]]]

    # ------------------------------------------------------------------ API
    def faces(self, frame: np.ndarray) -> List[Detection]:
        """Run the detector once on this frame (BGR or gray uint8); no tracking state is used or changed."""
        raise NotImplementedError

    def detect(self, frame: np.ndarray) -> List[Box]:
        """:meth:`faces`, boxes only."""
        return [d.box for d in self.faces(frame)]

    def reset(self) -> None:
        self._count = 0
        self._templates = []

    def __call__(self, frame: np.ndarray) -> List[Detection]:
        """The faces of this frame of a stream: detected every ``every`` frames, template-tracked in between."""
        run = self._count % self.cfg.every == 0 or not self._templates
        self._count += 1
        if self.cfg.every == 1:
            return self.faces(frame)
        small, f = _downscale(to_gray(frame), TRACK_WIDTH)
        if run:
            found = self.faces(frame)
            self._templates = []
            for d in found:
                x, y, w, h = (int(round(v * f)) for v in d.box)
                patch = small[max(0, y):y + h, max(0, x):x + w]
                if patch.shape[0] >= 4 and patch.shape[1] >= 4:
                    self._templates.append((patch.copy(), (max(0, x), max(0, y)), d, (max(0, x), max(0, y))))
            return found
        return self._track(small, f, frame.shape)

    # ------------------------------------------------------------------ tracking
    def _track(self, small: np.ndarray, f: float, shape: Tuple[int, ...]) -> List[Detection]:
        H, W = small.shape[:2]
        out, templates = [], []
        for patch, (x, y), d, (x0_det, y0_det) in self._templates:
            ph, pw = patch.shape[:2]
            pad_x, pad_y = max(4, pw // 2), max(4, ph // 2)
            x0, y0 = max(0, x - pad_x), max(0, y - pad_y)
            x1, y1 = min(W, x + pw + pad_x), min(H, y + ph + pad_y)
            window = small[y0:y1, x0:x1]
            if window.shape[0] < ph or window.shape[1] < pw:
                continue
            res = cv2.matchTemplate(window, patch, cv2.TM_CCOEFF_NORMED)
            _, score, _, loc = cv2.minMaxLoc(res)
            if score < self.cfg.track_threshold:
                continue
            nx, ny = x0 + loc[0], y0 + loc[1]
            dx, dy = (nx - x0_det) / f, (ny - y0_det) / f  # motion since the detection, frame pixels
            box = _clip_box(d.box[0] + dx, d.box[1] + dy, d.box[2], d.box[3], shape)
            if box is None:
                continue
            lm = None if d.landmarks is None else tuple((px + dx, py + dy) for px, py in d.landmarks)
            out.append(Detection(box, float(score), lm))
            templates.append((patch, (nx, ny), d, (x0_det, y0_det)))
        self._templates = templates
        return out


class HaarDetector(FaceDetector):
    """OpenCV's frontal-face Haar cascade on an equalised gray frame (the paper's detector)."""

    name = "haar"

    def __init__(self, cfg: Optional[DetectConfig] = None) -> None:
        cfg = cfg or DetectConfig(detector="haar")
        if cfg.detector != "haar":
            cfg = replace(cfg, detector="haar")
        super(HaarDetector, self).__init__(cfg)
        path = cascade_path(cfg.cascade)
        self._cascade = cv2.CascadeClassifier(path)
        if self._cascade.empty():
            raise DetectorError("cv2.CascadeClassifier could not load {}; the file is not a cascade".format(path))
        self.describe = {"name": "haar", "cascade": os.path.basename(path), "detect_width": cfg.width,
                         "scale_factor": cfg.scale_factor, "min_neighbors": cfg.min_neighbors}

    def faces(self, frame: np.ndarray) -> List[Detection]:
        gray = to_gray(frame)
        small, f = _downscale(gray, self.cfg.width)
        if self.cfg.equalize:
            small = cv2.equalizeHist(small)
        m = max(1, int(round(self.cfg.min_size * f)))
        found = self._cascade.detectMultiScale(small, scaleFactor=self.cfg.scale_factor,
                                               minNeighbors=self.cfg.min_neighbors, minSize=(m, m))
        boxes = []
        for b in (found if len(found) else []):
            box = _clip_box(*(float(v) / f for v in b), shape=gray.shape)
            if box is not None:
                boxes.append(box)
        return [Detection(b) for b in _suppress(boxes, self.cfg.max_faces)]


def yunet_support() -> Optional[str]:
    """None when this OpenCV can run YuNet, else the reason (for the fallback message)."""
    if not hasattr(cv2, "FaceDetectorYN"):
        return ("this OpenCV ({}) has no cv2.FaceDetectorYN (OpenCV >= 4.8 has it: pip install "
                "'opencv-python-headless>=4.8,<5')".format(cv2.__version__))
    return None


class YuNetDetector(FaceDetector):
    """YuNet (``cv2.FaceDetectorYN``): boxes, five landmarks and a score per face."""

    name = "yunet"

    def __init__(self, cfg: Optional[DetectConfig] = None) -> None:
        cfg = cfg or DetectConfig()
        if cfg.detector != "yunet":
            cfg = replace(cfg, detector="yunet")
        super(YuNetDetector, self).__init__(cfg)
        reason = yunet_support()
        if reason is not None:
            raise DetectorError("YuNet unavailable: {}; or use --detector haar".format(reason))
        path = cfg.yunet_path
        if not os.path.isfile(path):
            raise DetectorError("YuNet model {} does not exist; {}".format(
                path, "reinstall ferry_robot (the file ships in ferry_robot/models/) or use --detector haar"
                if not cfg.yunet_model else "restore the file or re-write the release bundle"))
        digest = sha256_of(path)
        if cfg.yunet_sha256 and digest != cfg.yunet_sha256:
            raise DetectorError("YuNet model {} has sha256 {}, expected {}: the file was changed or corrupted; "
                                "restore it (see ferry_robot/models/PROVENANCE.md) or use --detector haar".format(
                                    path, digest, cfg.yunet_sha256))
        try:
            self._net = cv2.FaceDetectorYN.create(path, "", (320, 240), cfg.score_threshold, cfg.nms_threshold,
                                                  cfg.top_k)
        except cv2.error as e:
            raise DetectorError("cv2.FaceDetectorYN cannot load {} with OpenCV {} ({}); OpenCV >= 4.8 reads the "
                                "2023mar model; or use --detector haar".format(
                                    path, cv2.__version__, str(e).strip().splitlines()[-1]))
        self._size = (320, 240)
        self.path, self.sha256 = path, digest
        self.describe = {"name": "yunet", "file": os.path.basename(path), "sha256": digest,
                         "detect_width": cfg.width, "score_threshold": cfg.score_threshold,
                         "nms_threshold": cfg.nms_threshold, "top_k": cfg.top_k}

    def faces(self, frame: np.ndarray) -> List[Detection]:
        bgr = to_bgr(frame)
        small, f = _downscale(bgr, self.cfg.width)
        size = (small.shape[1], small.shape[0])
        if size != self._size:
            self._net.setInputSize(size)
            self._size = size
        _, rows = self._net.detect(np.ascontiguousarray(small))
        out = []
        for r in (rows if rows is not None else []):
            box = _clip_box(r[0] / f, r[1] / f, r[2] / f, r[3] / f, bgr.shape)
            if box is None or max(box[2], box[3]) < self.cfg.min_size:
                continue
            lm = tuple((float(r[4 + 2 * i]) / f, float(r[5 + 2 * i]) / f) for i in range(5))
            out.append(Detection(box, float(r[14]), lm))
        out.sort(key=lambda d: d.box[2] * d.box[3], reverse=True)
        return out[:self.cfg.max_faces]


def make_detector(cfg: Optional[DetectConfig] = None) -> FaceDetector:
    """The configured detector; YuNet falls back to Haar (with a warning saying why) where OpenCV cannot run it."""
    cfg = cfg or DetectConfig()
    if cfg.detector == "haar":
        return HaarDetector(cfg)
    reason = yunet_support()
    if reason is None:
        try:
            return YuNetDetector(cfg)
        except DetectorError as e:
            if "cannot load" not in str(e):  # missing or tampered file: the user must fix it, no silent fallback
                raise
            reason = str(e)
    log.warning("YuNet face detector unavailable: %s; falling back to the Haar cascade (the paper's baseline, "
                "lower recall; pass --detector haar to silence this)", reason)
    return HaarDetector(replace(cfg, detector="haar"))
