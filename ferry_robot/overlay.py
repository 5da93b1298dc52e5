"""The overlay: boxes, labels, per-emotion confidence bars and an emoji per face, drawn with cv2 primitives.

``Renderer.draw(frame, faces)`` returns an annotated copy (BGR uint8); it runs headless. Per face: the box, a tag
(label and confidence) and a panel with the avatar (an emoji of the top emotion), the top label and one confidence
bar per emotion; :meth:`Renderer.layout` keeps the panels off every face, tag, the HUD and each other (also with
6-8 faces close together), shrinking them or, as a last resort, moving them to a strip beside the image.
``VideoSink`` writes the annotated stream to a video file (atomically: a temp file created exclusively beside it, renamed on close;
frames of another size are letterboxed), ``write_image`` one image.
``TkWindow`` is the live window of the paper's GUI; tkinter is imported only when a window is opened, and
``display_available()`` says whether one can be (an X display and tkinter present).

A face, for drawing, is anything with ``box`` (x, y, w, h), ``label`` (str), ``scores`` (dict name -> p) and
optionally ``track_id``.
"""

from __future__ import annotations

import base64
import math
import os
import tempfile
from typing import Any, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

Color = Tuple[int, int, int]

# BGR colour of each emotion (box, tag, bar).
COLORS = {
    "angry": (40, 40, 220),
    "disgust": (60, 160, 60),
    "fear": (170, 90, 150),
    "happy": (0, 200, 255),
    "sad": (200, 120, 40),
    "surprise": (0, 140, 255),
    "neutral": (170, 170, 170),
}
_DEFAULT = (200, 200, 200)
_SKIN = {  # emoji face fill
    "angry": (60, 80, 235),
    "disgust": (110, 200, 140),
    "fear": (235, 215, 190),
}
_YELLOW = (40, 205, 255)
_INK = (30, 30, 30)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_AA = cv2.LINE_AA


class OverlayError(RuntimeError):
    """A sink or window cannot be opened (names the file or display and what to try)."""


def _pt(x: float, y: float) -> Tuple[int, int]:
    return int(round(x)), int(round(y))


def draw_emoji(img: np.ndarray, center: Tuple[int, int], r: int, label: str) -> None:
    """Draw an emoji of radius ``r`` mimicking ``label`` (one of the seven FER2013 emotions) in place."""
    cx, cy = center
    r = max(8, int(r))
    th = max(1, r // 9)
    cv2.circle(img, (cx, cy), r, _SKIN.get(label, _YELLOW), -1, _AA)
    cv2.circle(img, (cx, cy), r, _INK, th, _AA)
    ex, ey, er = 0.36 * r, cy - 0.18 * r, max(2, int(0.11 * r))
    left, right = _pt(cx - ex, ey), _pt(cx + ex, ey)
    # eyes
    if label == "happy":
        for e in (left, right):  # closed, smiling eyes: upward arcs
            cv2.ellipse(img, (e[0], e[1] + er), (2 * er, 2 * er), 0, 200, 340, _INK, th + 1, _AA)
    elif label in ("surprise", "fear"):
        for e in (left, right):  # wide open eyes with pupils
            cv2.circle(img, e, int(1.9 * er), (255, 255, 255), -1, _AA)
            cv2.circle(img, e, int(1.9 * er), _INK, th, _AA)
            cv2.circle(img, e, er, _INK, -1, _AA)
    elif label == "disgust":
        for e in (left, right):  # squinting
            cv2.line(img, _pt(e[0] - 1.6 * er, e[1]), _pt(e[0] + 1.6 * er, e[1]), _INK, th + 1, _AA)
    else:
        for e in (left, right):
            cv2.circle(img, e, er, _INK, -1, _AA)
    # brows
    by, bw = ey - 2.6 * er, 1.8 * er
    if label == "angry":  # down towards the nose
        cv2.line(img, _pt(cx - ex - bw, by - er), _pt(cx - ex + bw, by + er), _INK, th + 1, _AA)
        cv2.line(img, _pt(cx + ex + bw, by - er), _pt(cx + ex - bw, by + er), _INK, th + 1, _AA)
    elif label in ("sad", "fear"):  # up towards the nose
        cv2.line(img, _pt(cx - ex - bw, by + er), _pt(cx - ex + bw, by - er), _INK, th + 1, _AA)
        cv2.line(img, _pt(cx + ex + bw, by + er), _pt(cx + ex - bw, by - er), _INK, th + 1, _AA)
    elif label == "surprise":  # raised arcs
        for e in (left, right):
            cv2.ellipse(img, (e[0], int(by)), (int(bw), er), 0, 180, 360, _INK, th + 1, _AA)
    # mouth
    my = cy + 0.38 * r
    mw = 0.45 * r
    if label == "happy":
        cv2.ellipse(img, _pt(cx, my - 0.2 * r), _pt(mw, 0.32 * r), 0, 0, 180, _INK, -1, _AA)
        cv2.ellipse(img, _pt(cx, my - 0.2 * r + 0.14 * r), _pt(0.6 * mw, 0.12 * r), 0, 0, 180, (90, 90, 230), -1,
                    _AA)  # tongue
    elif label == "sad":
        cv2.ellipse(img, _pt(cx, my + 0.12 * r), _pt(mw * 0.8, 0.22 * r), 0, 180, 360, _INK, th + 1, _AA)
        cv2.ellipse(img, _pt(cx - ex, ey + 2.4 * er), (er, int(1.6 * er)), 0, 0, 360, (235, 160, 60), -1, _AA)
    elif label == "surprise":
        cv2.ellipse(img, _pt(cx, my), _pt(0.2 * r, 0.24 * r), 0, 0, 360, _INK, -1, _AA)
    elif label == "fear":
        cv2.ellipse(img, _pt(cx, my), _pt(mw * 0.8, 0.14 * r), 0, 0, 360, _INK, -1, _AA)
        cv2.line(img, _pt(cx - mw * 0.7, my), _pt(cx + mw * 0.7, my), (255, 255, 255), max(1, th), _AA)  # teeth
    elif label == "angry":
        cv2.ellipse(img, _pt(cx, my + 0.1 * r), _pt(mw * 0.7, 0.14 * r), 0, 180, 360, _INK, th + 1, _AA)
    elif label == "disgust":
        xs = np.linspace(cx - mw, cx + mw, 12)
        ys = my + 0.07 * r * np.sin((xs - cx) / mw * 2.5 * math.pi)
        pts = np.stack([xs, ys], 1).round().astype(np.int32)
        cv2.polylines(img, [pts], False, _INK, th + 1, _AA)
    else:  # neutral
        cv2.line(img, _pt(cx - mw * 0.7, my), _pt(cx + mw * 0.7, my), _INK, th + 1, _AA)


def _blend_rect(img: np.ndarray, x0: int, y0: int, x1: int, y1: int, color: Color, alpha: float) -> None:
    H, W = img.shape[:2]
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(W, x1), min(H, y1)
    if x1 <= x0 or y1 <= y0:
        return
    roi = img[y0:y1, x0:x1]
    roi[:] = (roi.astype(np.float32) * (1 - alpha) + np.array(color, np.float32) * alpha).astype(np.uint8)


Rect = Tuple[int, int, int, int]  # (x, y, w, h)


def _overlaps(a: Rect, b: Rect, pad: int = 0) -> bool:
    return (a[0] < b[0] + b[2] + pad and b[0] - pad < a[0] + a[2] and
            a[1] < b[1] + b[3] + pad and b[1] - pad < a[1] + a[3])


def _gap(a: Rect, b: Rect) -> float:
    """Distance between two rectangles (0 when they touch or overlap)."""
    dx = max(0, b[0] - (a[0] + a[2]), a[0] - (b[0] + b[2]))
    dy = max(0, b[1] - (a[1] + a[3]), a[1] - (b[1] + b[3]))
    return math.hypot(dx, dy)


class Layout(object):
    """Where the panels go: ``panels[i]`` is face i's panel rect on a canvas of ``canvas`` = (h, w) (wider than the
    frame only with the side strip), drawn at ``scale`` of the full panel size."""

    def __init__(self, panels: List[Rect], scale: float, canvas: Tuple[int, int], strip: bool) -> None:
        self.panels, self.scale, self.canvas, self.strip = panels, scale, canvas, strip

    def __repr__(self) -> str:
        return "Layout(scale={}, strip={}, canvas={}, panels={})".format(self.scale, self.strip, self.canvas,
                                                                         self.panels)


class Renderer:
    """Draws the per-face overlay; ``labels`` fixes the bar order (the bundle's labels).

    Panel placement (:meth:`layout`) guarantees that no panel overlaps another panel, a face box, a face's tag or the
    HUD: each panel goes right of, left of, below or above its face when that spot is free, else to the free spot
    nearest the face (an occupancy grid of 4 px cells), at full size, else at 80 % or 65 % (bars abbreviated) —
    a smaller size is also tried when a panel would land more than ``NEAR`` px from its face; when even that fails
    (many faces filling the frame) the panels go into a strip to the right of the camera image,
    numbered like their faces' tags, so nothing of the image is covered."""

    CELL = 4  # px, occupancy-grid resolution of the free-spot search
    NEAR = 24  # px; a panel farther than this from its face makes the layout try a smaller panel size
    GAP = 6  # px between a face box and its panel (classic spots)
    PAD = 2  # px kept free around every obstacle

    def __init__(self, labels: Sequence[str], panel_width: int = 150, row: int = 15, emoji: bool = True,
                 hud: bool = True, scales: Sequence[float] = (1.0, 0.8, 0.65)) -> None:
        self.labels = tuple(labels)
        self.panel_width = panel_width
        self.row = row
        self.emoji = emoji
        self.hud = hud
        self.scales = tuple(scales)
        self.last_layout = None  # type: Optional[Layout]
        self.last_obstacles = []  # type: List[Rect]

    # ------------------------------------------------------------------ geometry
    def panel_size(self, scale: float = 1.0) -> Tuple[int, int]:
        header = int(round((46 if self.emoji else 4) * scale))
        return (int(round(self.panel_width * scale)),
                header + int(round(self.row * scale)) * len(self.labels) + int(round(6 * scale)))

    @staticmethod
    def tag_text(face: Any, number: Optional[int] = None) -> str:
        tid = getattr(face, "track_id", None)
        tag = "{} {:.0f}%".format(face.label, 100 * float(face.scores.get(face.label, 0.0)))
        if tid is not None:
            tag = "#{} {}".format(tid, tag)
        elif number is not None:
            tag = "#{} {}".format(number, tag)
        return tag

    @staticmethod
    def tag_font(box: Sequence[int], text: str) -> float:
        """Font scale of a face's tag: 0.5, smaller (down to 0.35) when the text is wider than the box."""
        (tw, _), _ = cv2.getTextSize(text, _FONT, 0.5, 1)
        w = int(box[2])
        return 0.5 if tw + 6 <= w else max(0.35, 0.5 * (w - 6) / float(tw))

    @classmethod
    def tag_rect(cls, box: Sequence[int], text: str, shape: Tuple[int, ...]) -> Rect:
        """The filled tag rectangle drawn with a face: above its box, or below it when there is no room above."""
        x, y, w, h = (int(v) for v in box)
        (tw, tht), _ = cv2.getTextSize(text, _FONT, cls.tag_font(box, text), 1)
        ty = y - 6 if y - tht - 10 >= 0 else y + h + tht + 6
        return (x, ty - tht - 4, tw + 6, tht + 8)

    def hud_rect(self, shape: Tuple[int, ...], text: str) -> Rect:
        (tw, tht), _ = cv2.getTextSize(text, _FONT, 0.5, 1)
        H = shape[0]
        return (0, H - tht - 12, tw + 12, tht + 12)

    def _classic(self, box: Rect, pw: int, ph: int) -> List[Tuple[int, int]]:
        x, y, w, h = box
        g = self.GAP
        return [(x + w + g, y), (x - g - pw, y), (x, y + h + g), (x, y - g - ph),
                (x + w + g, y + h - ph), (x - g - pw, y + h - ph), (x + w - pw, y + h + g), (x + w - pw, y - g - ph)]

    def _grid_spot(self, occ: np.ndarray, box: Rect, pw: int, ph: int) -> Optional[Tuple[int, int]]:
        """The free grid position nearest ``box`` for a pw x ph panel, or None."""
        c = self.CELL
        cw, ch = -(-pw // c), -(-ph // c)
        gh, gw = occ.shape
        if cw > gw or ch > gh:
            return None
        s = cv2.integral(occ.astype(np.uint8))  # (gh + 1, gw + 1)
        win = s[ch:, cw:] - s[:-ch, cw:] - s[ch:, :-cw] + s[:-ch, :-cw]  # (gh - ch + 1, gw - cw + 1)
        ys, xs = np.nonzero(win == 0)
        if len(xs) == 0:
            return None
        px, py = xs * c, ys * c
        bx, by, bw, bh = box
        dx = np.maximum(0, np.maximum(bx - (px + pw), px - (bx + bw)))
        dy = np.maximum(0, np.maximum(by - (py + ph), py - (by + bh)))
        cost = np.hypot(dx, dy) + 1e-3 * (np.abs(px - (bx + bw)) + np.abs(py - by))
        k = int(np.argmin(cost))
        return int(px[k]), int(py[k])

    def layout(self, shape: Tuple[int, ...], boxes: Sequence[Sequence[int]], obstacles: Sequence[Rect] = ()
               ) -> Layout:
        """Panel rects for faces at ``boxes`` on a frame of ``shape``, clear of every box, of ``obstacles`` (tags,
        HUD) and of each other (see the class doc)."""
        H, W = shape[:2]
        boxes = [tuple(int(v) for v in b) for b in boxes]  # type: List[Rect]
        blocked = list(boxes) + [tuple(int(v) for v in o) for o in obstacles]  # type: List[Rect]
        c = self.CELL
        fits = []  # (largest panel-to-face gap, scale index, layout) of every scale at which all panels fit
        for si, scale in enumerate(self.scales):
            pw, ph = self.panel_size(scale)
            occ = np.zeros((H // c, W // c), bool)

            def mark(r: Rect) -> None:
                x0, y0 = max(0, (r[0] - self.PAD) // c), max(0, (r[1] - self.PAD) // c)
                x1, y1 = -(-(r[0] + r[2] + self.PAD) // c), -(-(r[1] + r[3] + self.PAD) // c)
                occ[y0:max(y0, y1), x0:max(x0, x1)] = True

            for r in blocked:
                mark(r)
            taken = []  # type: List[Rect]
            for box in boxes:
                spot = None
                for px, py in self._classic(box, pw, ph):
                    r = (px, py, pw, ph)
                    if (px >= 0 and py >= 0 and px + pw <= W and py + ph <= H and
                            not any(_overlaps(r, o, self.PAD) for o in blocked + taken)):
                        spot = r
                        break
                if spot is None:
                    xy = self._grid_spot(occ, box, pw, ph)
                    if xy is None:
                        break
                    spot = (xy[0], xy[1], pw, ph)
                taken.append(spot)
                mark(spot)
            else:
                far = max([_gap(r, b) for r, b in zip(taken, boxes)] or [0.0])
                if far <= self.NEAR:
                    return Layout(taken, scale, (H, W), False)
                fits.append((far, si, Layout(taken, scale, (H, W), False)))
        if fits:  # no scale keeps every panel beside its face: the one whose farthest panel is nearest
            return min(fits, key=lambda t: (t[0], t[1]))[2]
        # the side strip: columns of the smallest panels right of the image
        scale = self.scales[-1]
        pw, ph = self.panel_size(scale)
        per_col = max(1, (H - self.GAP) // (ph + self.GAP))
        panels = []
        for i in range(len(boxes)):
            col, k = divmod(i, per_col)
            panels.append((W + self.GAP + col * (pw + self.GAP), self.GAP + k * (ph + self.GAP), pw, ph))
        cols = -(-len(boxes) // per_col) if boxes else 0
        return Layout(panels, scale, (max(H, ph + 2 * self.GAP), W + cols * (pw + self.GAP) + self.GAP), True)

    # ------------------------------------------------------------------ drawing
    def _panel(self, img: np.ndarray, face: Any, rect: Rect, scale: float, number: Optional[int] = None) -> None:
        scores = face.scores  # type: Dict[str, float]
        px, py, pw, ph = rect
        s = scale
        row = int(round(self.row * s))
        header = ph - row * len(self.labels) - int(round(6 * s))
        compact = s < 0.9
        _blend_rect(img, px, py, px + pw, py + ph, (25, 25, 25), 0.62)
        if number is not None:
            cv2.rectangle(img, (px, py), (px + pw - 1, py + ph - 1), COLORS.get(face.label, _DEFAULT), 1)
        if self.emoji:
            draw_emoji(img, _pt(px + 24 * s, py + 23 * s), int(round(19 * s)), face.label)
            tag = face.label if number is None else "#{} {}".format(number, face.label)
            cv2.putText(img, tag, _pt(px + 50 * s, py + 22 * s), _FONT, max(0.34, 0.5 * s), (255, 255, 255), 1, _AA)
            p = scores.get(face.label, 0.0)
            cv2.putText(img, "{:.0f}%".format(100 * p), _pt(px + 50 * s, py + 39 * s), _FONT, max(0.3, 0.42 * s),
                        (220, 220, 220), 1, _AA)
        name_w = 62 if not compact else 30
        bx0, bx1 = px + int(round(name_w * s)), px + pw - int(round(36 * s))
        font = 0.36 if not compact else 0.3
        for i, name in enumerate(self.labels):
            ry = py + header + i * row
            p = float(scores.get(name, 0.0))
            color = COLORS.get(name, _DEFAULT)
            text_y = ry + int(round(row * 0.73))
            cv2.putText(img, name[:8] if not compact else name[:3], (px + max(2, int(round(5 * s))), text_y), _FONT,
                        font, (235, 235, 235), 1, _AA)
            inset = max(1, int(round(3 * s)))
            cv2.rectangle(img, (bx0, ry + inset), (bx1, ry + row - inset), (70, 70, 70), -1)
            fill = bx0 + int(round((bx1 - bx0) * min(1.0, max(0.0, p))))
            if fill > bx0:
                cv2.rectangle(img, (bx0, ry + inset), (fill, ry + row - inset), color, -1)
            cv2.putText(img, "{:3.0f}".format(100 * p), (bx1 + max(1, int(round(3 * s))), text_y), _FONT, font,
                        (235, 235, 235), 1, _AA)

    def _hud_text(self, n: int, fps: Optional[float], total_ms: Optional[float]) -> str:
        parts = ["faces {}".format(n)]
        if fps is not None:
            parts.append("{:.0f} FPS".format(fps))
        if total_ms is not None:
            parts.append("{:.1f} ms".format(total_ms))
        return "  ".join(parts)

    def draw(self, frame: np.ndarray, faces: Sequence[Any], fps: Optional[float] = None,
             total_ms: Optional[float] = None) -> np.ndarray:
        """An annotated copy of ``frame`` (BGR uint8): the frame's size, or wider by the side strip when the panels
        do not fit beside the faces."""
        img = frame.copy() if frame.ndim == 3 else cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        boxes = [tuple(int(v) for v in f.box) for f in faces]
        obstacles = []  # type: List[Rect]
        hud = self._hud_text(len(faces), fps, total_ms) if self.hud else None
        if hud is not None:
            obstacles.append(self.hud_rect(img.shape, hud))
        # with several faces, tags and panels carry the same number (the track id when tracking)
        numbers = [getattr(f, "track_id", None) if getattr(f, "track_id", None) is not None else
                   (i + 1 if len(faces) > 1 else None) for i, f in enumerate(faces)]
        tags = [self.tag_text(f, n) for f, n in zip(faces, numbers)]
        obstacles += [self.tag_rect(b, t, img.shape) for b, t in zip(boxes, tags)]
        lay = self.layout(img.shape, boxes, obstacles)
        self.last_layout, self.last_obstacles = lay, obstacles  # what this frame's panels avoided (for the tests)
        if lay.strip:  # panels beside the image
            numbers = [n if n is not None else i + 1 for i, n in enumerate(numbers)]
            tags = [self.tag_text(f, n) for f, n in zip(faces, numbers)]
            canvas = np.full((lay.canvas[0], lay.canvas[1], 3), 32, np.uint8)
            canvas[:img.shape[0], :img.shape[1]] = img
            img = canvas
        for face, box, tag in zip(faces, boxes, tags):
            x, y, w, h = box
            color = COLORS.get(face.label, _DEFAULT)
            cv2.rectangle(img, (x, y), (x + w, y + h), color, 2, _AA)
            tx, ty, tw, th = self.tag_rect(box, tag, frame.shape)
            cv2.rectangle(img, (tx, ty), (tx + tw, ty + th), color, -1)
            cv2.putText(img, tag, (tx + 3, ty + th - 4), _FONT, self.tag_font(box, tag), _INK, 1, _AA)
        for face, rect, n in zip(faces, lay.panels, numbers):
            self._panel(img, face, rect, lay.scale, n)
        if hud is not None:
            hx, hy, hw, hh = self.hud_rect(frame.shape, hud)
            _blend_rect(img, hx, hy, hx + hw, hy + hh, (0, 0, 0), 0.55)  # bottom left: clear of face tags
            cv2.putText(img, hud, (6, hy + hh - 6), _FONT, 0.5, (255, 255, 255), 1, _AA)
        return img


# ---------------------------------------------------------------------- sinks
def write_image(path: str, img: np.ndarray) -> None:
    """Encode by the file's extension and write atomically."""
    ext = os.path.splitext(path)[1] or ".png"
    ok, buf = cv2.imencode(ext, img)
    if not ok:
        raise OverlayError("cannot encode an image as {!r} for {}; use .png or .jpg".format(ext, path))
    write_bytes_atomic(path, buf.tobytes())


def write_bytes_atomic(path: str, data: bytes) -> None:
    """``data`` into a temp file created exclusively beside ``path`` (``mkstemp``: a random name no planted
    symlink can pre-empt), then renamed onto ``path``; a failed write leaves ``path`` as it was."""
    fd, tmp = tempfile.mkstemp(prefix=".ferry-", suffix=os.path.splitext(path)[1],
                               dir=os.path.dirname(os.path.abspath(path)))
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def letterbox(img: np.ndarray, size: Tuple[int, int]) -> np.ndarray:
    """``img`` scaled to fit (w, h) = ``size`` with its aspect ratio kept, centred on black."""
    w, h = size
    f = min(w / float(img.shape[1]), h / float(img.shape[0]))
    nw, nh = max(1, int(round(img.shape[1] * f))), max(1, int(round(img.shape[0] * f)))
    out = np.zeros((h, w, 3), np.uint8)
    x0, y0 = (w - nw) // 2, (h - nh) // 2
    out[y0:y0 + nh, x0:x0 + nw] = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
    return out


class VideoSink:
    """Annotated frames -> a video file (.avi: MJPG, .mp4: mp4v); renamed into place on close()."""

    _FOURCC = {".avi": "MJPG", ".mp4": "mp4v", ".mkv": "MJPG"}

    def __init__(self, path: str, fps: float = 30.0) -> None:
        root, ext = os.path.splitext(path)
        if ext.lower() not in self._FOURCC:
            raise OverlayError("video output {} must end in one of {}".format(path, sorted(self._FOURCC)))
        self.path, self.fps = path, float(fps) if fps and fps > 0 else 30.0
        fd, self._tmp = tempfile.mkstemp(prefix=".ferry-", suffix=ext, dir=os.path.dirname(os.path.abspath(path)))
        os.close(fd)  # an exclusive, random name beside the output; renamed onto it on close()
        self._fourcc = cv2.VideoWriter_fourcc(*self._FOURCC[ext.lower()])
        self._writer = None  # type: Optional[cv2.VideoWriter]
        self.frames = 0

    def write(self, img: np.ndarray) -> None:
        if self._writer is None:
            h, w = img.shape[:2]
            self._writer = cv2.VideoWriter(self._tmp, self._fourcc, self.fps, (w, h))
            if not self._writer.isOpened():
                raise OverlayError("cv2.VideoWriter cannot open {}; try an .avi path".format(self._tmp))
            self._size = (w, h)
        if (img.shape[1], img.shape[0]) != self._size:
            img = letterbox(img, self._size)
        self._writer.write(img)
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
            os.replace(self._tmp, self.path)
        elif os.path.exists(self._tmp):  # no frame was written: no output, and no temp file left behind
            os.unlink(self._tmp)


# ---------------------------------------------------------------------- live window
def display_available() -> bool:
    """True when a Tk window can be opened: DISPLAY is set and tkinter imports."""
    if not os.environ.get("DISPLAY"):
        return False
    try:
        import tkinter  # noqa: F401
    except ImportError:
        return False
    return True


class TkWindow:
    """A live Tk window showing annotated frames (the paper's GUI). ``show()`` returns False once closed."""

    def __init__(self, title: str = "ferry-robot") -> None:
        if not os.environ.get("DISPLAY"):
            raise OverlayError("no display: DISPLAY is unset; drop --show, or write the overlay with --out FILE")
        try:
            import tkinter
        except ImportError as e:
            raise OverlayError("tkinter is not available ({}); install python3-tk or use --out FILE".format(e))
        try:
            self._tk = tkinter
            self.root = tkinter.Tk()
        except tkinter.TclError as e:
            raise OverlayError("cannot open a Tk window on DISPLAY={} ({})".format(os.environ.get("DISPLAY"), e))
        self.root.title(title)
        self.label = tkinter.Label(self.root)
        self.label.pack()
        self.closed = False
        self.root.protocol("WM_DELETE_WINDOW", self.close)
        self.root.bind("<Escape>", lambda _e: self.close())
        self.root.bind("q", lambda _e: self.close())
        self._photo = None

    def show(self, img: np.ndarray) -> bool:
        if self.closed:
            return False
        ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if ok:
            self._photo = self._tk.PhotoImage(data=base64.b64encode(buf.tobytes()))
            self.label.configure(image=self._photo)
        try:
            self.root.update()
        except self._tk.TclError:
            self.closed = True
        return not self.closed

    def wait(self, poll_s: float = 0.05) -> None:
        """Keep the window up until it is closed (window button, Esc or q): for a single --image."""
        import time

        while not self.closed:
            try:
                self.root.update()
            except self._tk.TclError:
                self.closed = True
                break
            time.sleep(poll_s)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self.root.destroy()
            except self._tk.TclError:
                pass
