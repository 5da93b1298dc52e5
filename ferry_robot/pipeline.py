"""One frame through the runtime: detect -> crop (aligned) -> preprocess -> classify (one batch) -> track -> render.

``Pipeline.process(frame)`` returns a :class:`FrameResult` with the faces, the annotated frame and per-stage
timings in milliseconds (``detect``, ``preprocess`` (crop, alignment, resize to the manifest's size), ``classify``
(TTA views, normalisation, one ONNX batch, merge, softmax), ``render`` and ``total`` = the whole call, tracking
included). The detector comes from the bundle (:func:`detect_config`: the manifest's ``detector`` block, else the
vendored YuNet; ``detector="haar"`` for the paper's cascade). Frames are checked first: ``check_frame`` raises
:class:`BadFrame` with the reason for an empty, undecodable, oddly shaped or wrongly typed frame, so a caller can
log a warning and skip it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

from ferry_robot.classifier import Classifier
from ferry_robot.crop import CropPolicy
from ferry_robot.detect import DetectConfig, Detection, FaceDetector, make_detector, to_gray
from ferry_robot.overlay import Renderer
from ferry_robot.preprocess import Preprocess
from ferry_robot.track import TrackConfig, Tracker

Box = Tuple[int, int, int, int]
MIN_SIDE, MAX_SIDE = 32, 8192  # frame sides outside this range are rejected


def detect_config(bundle: Any, detector: str = "yunet", **overrides: Any) -> DetectConfig:
    """The detector settings for ``bundle``: YuNet as its manifest names it (file, sha256, input width, thresholds),
    or the vendored YuNet when the manifest has no ``detector`` block; ``detector="haar"`` for the cascade.
    ``overrides`` are DetectConfig fields (``every``, ``max_faces``, ...)."""
    base = {"detector": detector}  # type: Dict[str, Any]
    block = getattr(bundle, "detector", None)
    if detector == "yunet" and block is not None:
        base.update(yunet_model=bundle.detector_path, yunet_sha256=block["sha256"],
                    detect_width=int(block["input_width"]), score_threshold=float(block["score_threshold"]),
                    nms_threshold=float(block["nms_threshold"]))
        if "top_k" in block:
            base["top_k"] = int(block["top_k"])
        if "min_size" in block:
            base["min_size"] = int(block["min_size"])
    base.update(overrides)
    return DetectConfig(**base)


class BadFrame(ValueError):
    """A frame that cannot be processed; the message says why (it is skipped, with a warning)."""


def check_frame(frame: Any) -> np.ndarray:
    """Return the frame as a contiguous BGR (or gray) uint8 array, or raise BadFrame with the reason."""
    if frame is None:
        raise BadFrame("no image (empty read or undecodable bytes)")
    if not isinstance(frame, np.ndarray):
        raise BadFrame("frame is a {}, expected a numpy array".format(type(frame).__name__))
    if frame.size == 0:
        raise BadFrame("empty frame (shape {})".format(frame.shape))
    if frame.dtype != np.uint8:
        raise BadFrame("frame dtype is {}, expected uint8".format(frame.dtype))
    if frame.ndim not in (2, 3) or (frame.ndim == 3 and frame.shape[2] not in (1, 3, 4)):
        raise BadFrame("frame shape {} is not HxW, HxWx1, HxWx3 or HxWx4".format(frame.shape))
    h, w = frame.shape[:2]
    if min(h, w) < MIN_SIDE or max(h, w) > MAX_SIDE:
        raise BadFrame("frame size {}x{} is outside {}..{} px per side".format(w, h, MIN_SIDE, MAX_SIDE))
    if frame.ndim == 3 and frame.shape[2] == 4:
        frame = frame[:, :, :3]
    if frame.ndim == 3 and frame.shape[2] == 1:
        frame = frame[:, :, 0]
    return np.ascontiguousarray(frame)


@dataclass
class Face:
    box: Box
    label: str
    scores: Dict[str, float]
    track_id: Optional[int] = None
    raw: Optional[np.ndarray] = field(default=None, repr=False)  # this frame's unsmoothed probabilities
    landmarks: Optional[Tuple[Tuple[float, float], ...]] = field(default=None, repr=False)  # YuNet's 5 points

    def to_json(self) -> Dict[str, Any]:
        return {"box": [int(v) for v in self.box], "label": self.label,
                "scores": {k: round(float(v), 4) for k, v in self.scores.items()}}


@dataclass
class FrameResult:
    index: int
    faces: List[Face]
    timings_ms: Dict[str, float]
    annotated: Optional[np.ndarray] = field(default=None, repr=False)

    def to_json(self) -> Dict[str, Any]:
        """The CLI's JSON line: {"frame", "faces": [{"box", "label", "scores"}], "timings_ms"}."""
        return {"frame": int(self.index), "faces": [f.to_json() for f in self.faces],
                "timings_ms": {k: round(float(v), 3) for k, v in self.timings_ms.items()}}


class Pipeline:
    def __init__(self, classifier: Classifier, preprocess: Preprocess, detector: Optional[FaceDetector] = None,
                 crop: Optional[CropPolicy] = None, tracker: Optional[Tracker] = None,
                 renderer: Optional[Renderer] = None, clock: Callable[[], float] = time.perf_counter) -> None:
        self.classifier = classifier
        self.clock = clock  # stage timer (the benchmark passes time.thread_time for CPU time)
        self.preprocess = preprocess
        self.detector = detector or make_detector()
        self.crop = crop or CropPolicy()
        self.tracker = tracker  # None: no tracking/smoothing
        self.renderer = renderer if renderer is not None else Renderer(classifier.labels)
        self.labels = classifier.labels
        self._count = 0
        self._last = None  # type: Optional[float]
        self.fps = None  # type: Optional[float]

    @classmethod
    def from_bundle(cls, bundle: Any, threads: int = 2, detect: Optional[DetectConfig] = None,
                    crop: Optional[CropPolicy] = None, track: Optional[TrackConfig] = None,
                    smooth: bool = True, clock: Callable[[], float] = time.perf_counter,
                    tta: Optional[str] = None) -> "Pipeline":
        """``detect`` None: :func:`detect_config` (the bundle's YuNet); ``crop`` None: the bundle's crop policy
        (its manifest's ``crop`` block, else the detector's box); ``tta`` None: the bundle's TTA."""
        clf = Classifier.from_bundle(bundle, threads=threads, tta=tta)
        crop = crop or (bundle.crop_policy() if hasattr(bundle, "crop_policy") else CropPolicy())
        return cls(clf, bundle.preprocess, make_detector(detect or detect_config(bundle)), crop,
                   Tracker(track) if smooth else None, clock=clock)

    def warmup(self, shape: Tuple[int, ...] = (480, 640, 3)) -> None:
        """One unrecorded pass through the detector, the classifier and the renderer (each allocates on its first
        call), so the first real frame's timings are representative; no tracking state changes."""
        frame = np.full(shape, 128, np.uint8)
        self.detector.faces(frame)
        h, w = self.preprocess.size
        self.classifier.classify(np.full((1, h, w), 128, np.uint8))
        self.renderer.draw(frame, [])

    def reset(self) -> None:
        """Forget tracks and detector state (a new stream)."""
        self.detector.reset()
        if self.tracker is not None:
            self.tracker.reset()
        self._last, self.fps = None, None

    def _pixels(self, crops: List[np.ndarray]) -> np.ndarray:
        h, w = self.preprocess.size
        if not crops:
            return np.zeros((0, h, w), np.uint8)
        return np.stack([self.preprocess.resize(c) for c in crops])

    def classify_crops(self, crops: List[np.ndarray]) -> np.ndarray:
        """Gray crops -> probabilities (N, K), through the manifest's preprocessing and TTA (no tracking)."""
        return self.classifier.classify(self._pixels(crops))

    def process(self, frame: Any, index: Optional[int] = None, render: bool = True) -> FrameResult:
        t0 = self.clock()
        frame = check_frame(frame)
        dets = self.detector(frame)  # type: List[Detection]
        boxes = [d.box for d in dets]
        t1 = self.clock()
        gray = to_gray(frame)
        pixels = self._pixels([self.crop.crop(gray, d.box, d.landmarks) for d in dets])
        t2 = self.clock()
        probs = self.classifier.classify(pixels)
        t3 = self.clock()
        faces = []
        if self.tracker is not None:
            tracks = self.tracker.update(boxes, probs)
            for t, p, d in zip(tracks, probs, dets):
                faces.append(Face(t.box, self.labels[t.label], dict(zip(self.labels, t.probs.tolist())), t.id, p,
                                  d.landmarks))
        else:
            for d, p in zip(dets, probs):
                faces.append(Face(d.box, self.labels[int(np.argmax(p))], dict(zip(self.labels, p.tolist())), None,
                                  p, d.landmarks))
        t4 = self.clock()
        if self._last is not None:
            dt = t0 - self._last
            if dt > 0:
                self.fps = 1.0 / dt if self.fps is None else 0.9 * self.fps + 0.1 / dt
        self._last = t0
        annotated = None
        if render:
            annotated = self.renderer.draw(frame, faces, fps=self.fps, total_ms=1000.0 * (t4 - t0))
        t5 = self.clock()
        idx = self._count if index is None else index
        self._count += 1
        timings = {"detect": 1000.0 * (t1 - t0), "preprocess": 1000.0 * (t2 - t1), "classify": 1000.0 * (t3 - t2),
                   "render": 1000.0 * (t5 - t4), "total": 1000.0 * (t5 - t0)}
        return FrameResult(idx, faces, timings, annotated)
