"""The overlay: boxes, labels, per-emotion confidence bars and an emoji per face, drawn with cv2 primitives.

``Renderer.draw(frame, faces)`` returns an annotated copy (BGR uint8); it runs headless. ``VideoSink`` writes the
annotated stream to a video file (atomically: a ``.partial`` file renamed on close), ``write_image`` one image.
``TkWindow`` is the live window of the paper's GUI; tkinter is imported only when a window is opened, and
``display_available()`` says whether one can be (an X display and tkinter present).

A face, for drawing, is anything with ``box`` (x, y, w, h), ``label`` (str), ``scores`` (dict name -> p) and
optionally ``track_id``.
"""

from __future__ import annotations

import base64
import math
import os
from typing import Any, Dict, Optional, Sequence, Tuple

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


class Renderer:
    """Draws the per-face overlay; ``labels`` fixes the bar order (the bundle's labels)."""

    def __init__(self, labels: Sequence[str], panel_width: int = 150, row: int = 15, emoji: bool = True,
                 hud: bool = True) -> None:
        self.labels = tuple(labels)
        self.panel_width = panel_width
        self.row = row
        self.emoji = emoji
        self.hud = hud

    def panel_size(self) -> Tuple[int, int]:
        header = 46 if self.emoji else 4
        return self.panel_width, header + self.row * len(self.labels) + 6

    def _place(self, shape: Tuple[int, ...], box: Sequence[int], avoid: Sequence[Sequence[int]]) -> Tuple[int, int]:
        """Top-left of the panel: right, left, below or above the box, whichever covers least of ``avoid``."""
        H, W = shape[:2]
        x, y, w, h = (int(v) for v in box)
        pw, ph = self.panel_size()
        cands = [(x + w + 6, y), (x - 6 - pw, y), (x, y + h + 6), (x, y - 6 - ph)]
        best, best_cost = None, None
        for order, (px, py) in enumerate(cands):
            cost = 0.0
            if px < 0 or py < 0 or px + pw > W or py + ph > H:
                cost += 1e6  # leaves the frame: clamp only if nothing else fits
                px, py = max(0, min(W - pw, px)), max(0, min(H - ph, py))
            for ax, ay, aw, ah in list(avoid) + [(x, y - 24, w, h + 24)]:  # own box and its tag
                ix = max(0, min(px + pw, ax + aw) - max(px, ax))
                iy = max(0, min(py + ph, ay + ah) - max(py, ay))
                cost += ix * iy
            cost += order  # stable preference: right, left, below, above
            if best_cost is None or cost < best_cost:
                best, best_cost = (px, py), cost
        return best  # type: ignore[return-value]

    def _panel(self, img: np.ndarray, face: Any, origin: Tuple[int, int]) -> None:
        scores = face.scores  # type: Dict[str, float]
        pw, ph = self.panel_size()
        header = ph - self.row * len(self.labels) - 6
        px, py = origin
        _blend_rect(img, px, py, px + pw, py + ph, (25, 25, 25), 0.62)
        if self.emoji:
            draw_emoji(img, (px + 24, py + 23), 19, face.label)
            tag = face.label
            cv2.putText(img, tag, (px + 50, py + 22), _FONT, 0.5, (255, 255, 255), 1, _AA)
            p = scores.get(face.label, 0.0)
            cv2.putText(img, "{:.0f}%".format(100 * p), (px + 50, py + 39), _FONT, 0.42, (220, 220, 220), 1, _AA)
        bx0, bx1 = px + 62, px + pw - 36
        for i, name in enumerate(self.labels):
            ry = py + header + i * self.row
            p = float(scores.get(name, 0.0))
            color = COLORS.get(name, _DEFAULT)
            cv2.putText(img, name[:8], (px + 5, ry + 11), _FONT, 0.36, (235, 235, 235), 1, _AA)
            cv2.rectangle(img, (bx0, ry + 3), (bx1, ry + self.row - 3), (70, 70, 70), -1)
            fill = bx0 + int(round((bx1 - bx0) * min(1.0, max(0.0, p))))
            if fill > bx0:
                cv2.rectangle(img, (bx0, ry + 3), (fill, ry + self.row - 3), color, -1)
            cv2.putText(img, "{:3.0f}".format(100 * p), (bx1 + 3, ry + 11), _FONT, 0.36, (235, 235, 235), 1, _AA)

    def draw(self, frame: np.ndarray, faces: Sequence[Any], fps: Optional[float] = None,
             total_ms: Optional[float] = None) -> np.ndarray:
        img = frame.copy() if frame.ndim == 3 else cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        for face in faces:
            x, y, w, h = (int(v) for v in face.box)
            color = COLORS.get(face.label, _DEFAULT)
            cv2.rectangle(img, (x, y), (x + w, y + h), color, 2, _AA)
            tid = getattr(face, "track_id", None)
            tag = "{} {:.0f}%".format(face.label, 100 * float(face.scores.get(face.label, 0.0)))
            if tid is not None:
                tag = "#{} {}".format(tid, tag)
            (tw, tht), _ = cv2.getTextSize(tag, _FONT, 0.5, 1)
            ty = y - 6 if y - tht - 10 >= 0 else y + h + tht + 6
            cv2.rectangle(img, (x, ty - tht - 4), (x + tw + 6, ty + 4), color, -1)
            cv2.putText(img, tag, (x + 3, ty), _FONT, 0.5, _INK, 1, _AA)
        # panels avoid every face (with its tag above it) and the panels already placed
        tagged = [(int(f.box[0]), int(f.box[1]) - 24, int(f.box[2]), int(f.box[3]) + 24) for f in faces]
        taken = list(tagged)
        for i, face in enumerate(faces):
            px, py = self._place(img.shape, face.box, [b for j, b in enumerate(taken) if j != i])
            pw, ph = self.panel_size()
            taken.append((px, py, pw, ph))
            self._panel(img, face, (px, py))
        if self.hud:
            parts = ["faces {}".format(len(faces))]
            if fps is not None:
                parts.append("{:.0f} FPS".format(fps))
            if total_ms is not None:
                parts.append("{:.1f} ms".format(total_ms))
            text = "  ".join(parts)
            (tw, tht), _ = cv2.getTextSize(text, _FONT, 0.5, 1)
            H = img.shape[0]
            _blend_rect(img, 0, H - tht - 12, tw + 12, H, (0, 0, 0), 0.55)  # bottom left: clear of face tags
            cv2.putText(img, text, (6, H - 6), _FONT, 0.5, (255, 255, 255), 1, _AA)
        return img


# ---------------------------------------------------------------------- sinks
def write_image(path: str, img: np.ndarray) -> None:
    """Encode by the file's extension and write atomically."""
    ext = os.path.splitext(path)[1] or ".png"
    ok, buf = cv2.imencode(ext, img)
    if not ok:
        raise OverlayError("cannot encode an image as {!r} for {}; use .png or .jpg".format(ext, path))
    tmp = path + ".partial"
    with open(tmp, "wb") as f:
        f.write(buf.tobytes())
    os.replace(tmp, path)


class VideoSink:
    """Annotated frames -> a video file (.avi: MJPG, .mp4: mp4v); renamed into place on close()."""

    _FOURCC = {".avi": "MJPG", ".mp4": "mp4v", ".mkv": "MJPG"}

    def __init__(self, path: str, fps: float = 30.0) -> None:
        root, ext = os.path.splitext(path)
        if ext.lower() not in self._FOURCC:
            raise OverlayError("video output {} must end in one of {}".format(path, sorted(self._FOURCC)))
        self.path, self.fps = path, float(fps) if fps and fps > 0 else 30.0
        self._tmp = root + ".partial" + ext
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
            img = cv2.resize(img, self._size)
        self._writer.write(img)
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
            os.replace(self._tmp, self.path)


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

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self.root.destroy()
            except self._tk.TclError:
                pass
