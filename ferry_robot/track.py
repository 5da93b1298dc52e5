"""Per-face tracks with temporal smoothing, so labels do not flicker.

Each frame's faces are matched to the live tracks greedily by box IoU (highest first). A matched track's
probabilities are an exponential moving average (``alpha`` = weight of the newest frame; with 0.25 a sustained
change of expression holds 44 % of the weight after 2 frames and 76 % after 5) and its label
changes only when another emotion's smoothed probability beats the current label's by ``switch_margin``
(hysteresis). With the defaults a confident change (p 0.8) shows after 4 frames (~130 ms at 30 FPS), while a face
whose raw top class flips (p 0.5 vs 0.6) on 30 % of frames switches label about once per 60 frames instead of
every 2-3 (simulated over 20 x 300 frames). A track that is not seen for ``max_missed`` frames is dropped; a new
face starts a new track with its raw probabilities.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple

import numpy as np

from ferry_robot.detect import iou

Box = Tuple[int, int, int, int]


@dataclass(frozen=True)
class TrackConfig:
    alpha: float = 0.25  # EMA weight of the newest probabilities (1.0 = no smoothing)
    box_alpha: float = 0.6  # EMA weight of the newest box (reduces box jitter)
    iou_match: float = 0.3  # minimum IoU to continue a track
    max_missed: int = 5  # frames a track survives unseen
    switch_margin: float = 0.15  # a new label must beat the current one by this much probability

    def __post_init__(self) -> None:
        errors = []
        for k in ("alpha", "box_alpha"):
            v = getattr(self, k)
            if not 0.0 < v <= 1.0:
                errors.append("{} must be in (0, 1], got {}".format(k, v))
        if not 0.0 <= self.iou_match < 1.0:
            errors.append("iou_match must be in [0, 1), got {}".format(self.iou_match))
        if self.max_missed < 0:
            errors.append("max_missed must be >= 0, got {}".format(self.max_missed))
        if not 0.0 <= self.switch_margin < 1.0:
            errors.append("switch_margin must be in [0, 1), got {}".format(self.switch_margin))
        if errors:
            raise ValueError("; ".join(errors))


@dataclass
class Track:
    id: int
    box: Box
    probs: np.ndarray  # smoothed probabilities
    label: int  # index of the shown label (with hysteresis)
    hits: int = 1
    missed: int = 0
    _boxf: Optional[np.ndarray] = field(default=None, repr=False)


class Tracker:
    def __init__(self, cfg: Optional[TrackConfig] = None) -> None:
        self.cfg = cfg or TrackConfig()
        self.tracks = []  # type: List[Track]
        self._next_id = 1

    def reset(self) -> None:
        self.tracks = []
        self._next_id = 1

    def update(self, boxes: Sequence[Box], probs: np.ndarray) -> List[Track]:
        """Fold one frame's faces in; returns the track of each face, in the order of ``boxes``."""
        cfg = self.cfg
        probs = np.asarray(probs, dtype=np.float32).reshape(len(boxes), -1) if len(boxes) else probs
        pairs = sorted(((iou(t.box, b), ti, bi) for ti, t in enumerate(self.tracks) for bi, b in enumerate(boxes)),
                       reverse=True)
        used_t, used_b = set(), set()
        assigned = [None] * len(boxes)  # type: List[Optional[Track]]
        for score, ti, bi in pairs:
            if score < cfg.iou_match:
                break
            if ti in used_t or bi in used_b:
                continue
            used_t.add(ti)
            used_b.add(bi)
            t = self.tracks[ti]
            bf = np.asarray(boxes[bi], dtype=np.float64)
            t._boxf = bf if t._boxf is None else cfg.box_alpha * bf + (1 - cfg.box_alpha) * t._boxf
            t.box = tuple(int(round(v)) for v in t._boxf)  # type: ignore[assignment]
            t.probs = (cfg.alpha * probs[bi] + (1 - cfg.alpha) * t.probs).astype(np.float32)
            top = int(np.argmax(t.probs))
            if top != t.label and t.probs[top] >= t.probs[t.label] + cfg.switch_margin:
                t.label = top
            t.hits += 1
            t.missed = 0
            assigned[bi] = t
        survivors = []
        for ti, t in enumerate(self.tracks):
            if ti not in used_t:
                t.missed += 1
                if t.missed > cfg.max_missed:
                    continue
            survivors.append(t)
        for bi, b in enumerate(boxes):
            if assigned[bi] is None:
                p = probs[bi].astype(np.float32)
                t = Track(id=self._next_id, box=tuple(int(v) for v in b), probs=p, label=int(np.argmax(p)),
                          _boxf=np.asarray(b, dtype=np.float64))
                self._next_id += 1
                survivors.append(t)
                assigned[bi] = t
        self.tracks = survivors
        return [t for t in assigned if t is not None]
