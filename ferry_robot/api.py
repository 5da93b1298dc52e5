"""A Python API in the habit of the ``fer`` package, over the runtime's own pipeline (the CLI's and the ROS node's).

    import cv2
    from ferry_robot import EmotionRecognizer
    r = EmotionRecognizer()                      # the release bundle (models/release/current, or the packaged one)
    r.detect_emotions(cv2.imread("group.jpg"))   # [{"box": [x, y, w, h], "emotions": {"angry": p, ...}}, ...]
    r.top_emotion(cv2.imread("face.jpg"))        # ("happy", 0.93), or (None, None) without a face

``analyze_video`` writes one CSV row per face per processed frame (frame, time in seconds, track id, box, the
seven scores, label) and ``plot_emotions`` draws the emotions over time as a PNG (OpenCV only: no matplotlib on
the robot). Python 3.8 compatible; numpy + opencv + onnxruntime.
"""

from __future__ import annotations

import csv
import os
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import cv2
import numpy as np

from ferry_robot.bundle import load_bundle
from ferry_robot.bundlepath import default_bundle
from ferry_robot.pipeline import Pipeline, detect_config

Image = Union[np.ndarray, str]
CSV_FIXED = ("frame", "time_s", "track_id", "x", "y", "w", "h")


class RecognizerError(ValueError):
    """Bad input to the API (an unreadable image, a missing video); the message names it and the fix."""


class EmotionRecognizer(object):
    """Faces and their emotions in BGR images, through the release bundle's detector, crop policy, model and TTA."""

    def __init__(self, bundle: Optional[str] = None, detector: str = "yunet", threads: int = 2,
                 tta: Optional[str] = None, detect_width: Optional[int] = None) -> None:
        self.bundle = load_bundle(bundle or default_bundle())
        overrides = {"every": 1}  # type: Dict[str, Any]
        if detect_width is not None:
            overrides["detect_width"] = detect_width
        self._detect = detect_config(self.bundle, detector, **overrides)
        self._threads, self._tta = threads, tta
        self.pipeline = self._pipeline(smooth=False)
        self.labels = tuple(self.pipeline.labels)

    def _pipeline(self, smooth: bool) -> Pipeline:
        return Pipeline.from_bundle(self.bundle, threads=self._threads, detect=self._detect,
                                    crop=self.bundle.crop_policy(),
                                    smooth=smooth, tta=self._tta)

    @staticmethod
    def _image(img: Image) -> np.ndarray:
        if isinstance(img, str):
            if not os.path.isfile(img):
                raise RecognizerError("{}: no such image file".format(img))
            arr = cv2.imread(img, cv2.IMREAD_COLOR)
            if arr is None:
                raise RecognizerError("{}: OpenCV cannot decode it; give a PNG or JPEG".format(img))
            return arr
        return img

    def detect_emotions(self, img: Image) -> List[Dict[str, Any]]:
        """Every face in ``img`` (a BGR array or an image path): ``{"box": [x, y, w, h], "emotions": {...}}``."""
        from ferry_robot.pipeline import BadFrame

        self.pipeline.reset()
        try:
            res = self.pipeline.process(self._image(img), render=False)
        except BadFrame as e:
            raise RecognizerError("image: {}".format(e))
        return [{"box": [int(v) for v in f.box], "emotions": {k: round(float(v), 4) for k, v in f.scores.items()}}
                for f in res.faces]

    def top_emotion(self, img: Image) -> Tuple[Optional[str], Optional[float]]:
        """(label, score) of the largest face, or (None, None) when there is none."""
        faces = self.detect_emotions(img)
        if not faces:
            return None, None
        face = max(faces, key=lambda f: f["box"][2] * f["box"][3])
        label = max(face["emotions"], key=face["emotions"].get)
        return label, face["emotions"][label]

    def analyze_video(self, path: str, csv_path: Optional[str] = None, every: int = 1,
                      max_frames: Optional[int] = None) -> List[Dict[str, Any]]:
        """One row per face per processed frame (tracked, smoothed like the robot's stream); written to
        ``csv_path`` when given. ``every``: process every k-th frame."""
        if not os.path.isfile(path):
            raise RecognizerError("{}: no such video file (a regular file is needed)".format(path))
        if every < 1:
            raise RecognizerError("every={}: give k >= 1".format(every))
        cap = cv2.VideoCapture(path)
        if not cap.isOpened():
            raise RecognizerError("{}: OpenCV cannot open it; re-encode it as MJPG .avi or H.264 .mp4".format(path))
        fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
        pipe = self._pipeline(smooth=True)
        rows = []  # type: List[Dict[str, Any]]
        i = done = 0
        try:
            while max_frames is None or done < max_frames:
                ok, frame = cap.read()
                if not ok:
                    break
                if i % every == 0:
                    rows += face_rows(pipe.process(frame, index=i, render=False), fps, self.labels)
                    done += 1
                i += 1
        finally:
            cap.release()
        if csv_path:
            write_csv(csv_path, rows, self.labels)
        return rows


def face_rows(res: Any, fps: float, labels: Sequence[str]) -> List[Dict[str, Any]]:
    """A ``FrameResult``'s faces as CSV rows: frame, time_s, track_id, box, the scores, label."""
    rows = []
    for f in res.faces:
        row = {"frame": res.index, "time_s": round(res.index / fps, 4), "track_id": f.track_id,
               "x": int(f.box[0]), "y": int(f.box[1]), "w": int(f.box[2]), "h": int(f.box[3])}
        row.update({k: round(float(f.scores[k]), 4) for k in labels})
        row["label"] = f.label
        rows.append(row)
    return rows


def write_csv(path: str, rows: Sequence[Dict[str, Any]], labels: Sequence[str]) -> None:
    """The rows as CSV (header: frame, time_s, track_id, x, y, w, h, the labels, label), written atomically."""
    import io

    from ferry_robot.overlay import write_bytes_atomic

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(CSV_FIXED) + list(labels) + ["label"], lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_bytes_atomic(path, buf.getvalue().encode())


def plot_emotions(rows: Sequence[Dict[str, Any]], labels: Sequence[str], path: str, size: Tuple[int, int] = (900, 420)
                  ) -> np.ndarray:
    """Emotions over time: per processed frame, the mean score of each emotion over its faces, one line per
    emotion (the overlay's colours), time in seconds on x. Written to ``path`` (PNG) and returned."""
    from ferry_robot.overlay import COLORS, _DEFAULT, write_image

    w, h = size
    left, right, top, bottom = 50, 120, 20, 40
    img = np.full((h, w, 3), 255, np.uint8)
    pw, ph = w - left - right, h - top - bottom
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)
    by_time = {}  # type: Dict[float, List[Dict[str, Any]]]
    for r in rows:
        by_time.setdefault(float(r["time_s"]), []).append(r)
    times = sorted(by_time)
    t_max = max(times[-1], 1e-6) if times else 1.0
    for k in range(5):  # y grid: 0, .25, .5, .75, 1
        y = top + int(round(ph * (1 - k / 4.0)))
        cv2.line(img, (left, y), (left + pw, y), (225, 225, 225), 1)
        cv2.putText(img, "{:.2f}".format(k / 4.0), (5, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(img, "0 s", (left - 5, h - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(img, "{:.1f} s".format(t_max), (left + pw - 30, h - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    for j, lab in enumerate(labels):
        color = COLORS.get(lab, _DEFAULT)
        pts = [(left + int(round(pw * t / t_max)),
                top + int(round(ph * (1 - float(np.mean([r[lab] for r in by_time[t]]))))))
               for t in times]
        if len(pts) > 1:
            cv2.polylines(img, [np.array(pts, np.int32)], False, color, 2, cv2.LINE_AA)
        elif pts:
            cv2.circle(img, pts[0], 3, color, -1)
        ly = top + 15 + 20 * j
        cv2.line(img, (left + pw + 10, ly - 4), (left + pw + 30, ly - 4), color, 3)
        cv2.putText(img, lab, (left + pw + 35, ly), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    write_image(path, img)
    return img
