"""The rendered overlay: boxes, labels, bars, emoji; headless image/video output; the Tk window when possible."""

from __future__ import annotations

import os
import shutil
import sys
import time

import cv2
import numpy as np
import pytest

from ferry_robot import LABELS
from ferry_robot.overlay import COLORS, Renderer, TkWindow, VideoSink, draw_emoji, write_image
from ferry_robot.pipeline import Face

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def faces():
    s1 = {k: 0.02 for k in LABELS}
    s1.update(happy=0.88)
    s2 = {k: 0.05 for k in LABELS}
    s2.update(sad=0.7)
    return [Face((60, 80, 120, 120), "happy", s1, 1), Face((380, 200, 110, 110), "sad", s2, 2)]


def test_overlay_draws_boxes_bars_and_emoji(tmp_path) -> None:
    frame = np.full((480, 640, 3), 128, np.uint8)
    before = frame.copy()
    r = Renderer(LABELS)
    out = r.draw(frame, faces(), fps=30.0, total_ms=12.3)
    assert np.array_equal(frame, before)  # input untouched
    assert out.shape == frame.shape and out.dtype == np.uint8
    # the box outline has the emotion's colour
    assert tuple(int(v) for v in out[140, 60]) == COLORS["happy"]
    assert tuple(int(v) for v in out[250, 380]) == COLORS["sad"]
    # the panel of face 1 sits right of its box and its 'happy' bar is filled about 88 % in happy's colour
    pw, ph = r.panel_size()
    px, py = 60 + 120 + 6, 80
    row = LABELS.index("happy")
    ry = py + (ph - r.row * len(LABELS) - 6) + row * r.row + r.row // 2
    bx0, bx1 = px + 62, px + pw - 36
    bar = out[ry, bx0:bx1]
    filled = np.all(bar == np.array(COLORS["happy"], np.uint8), axis=1).mean()
    assert 0.8 < filled < 0.95, filled
    # the emoji area differs from the plain panel background
    emoji = out[py + 5:py + 42, px + 5:px + 43].astype(int)
    assert emoji.std() > 30
    path = str(tmp_path / "overlay.png")
    write_image(path, out)
    assert np.array_equal(cv2.imread(path), out)


def test_each_emotion_has_its_own_emoji() -> None:
    imgs = []
    for label in LABELS:
        img = np.zeros((100, 100, 3), np.uint8)
        draw_emoji(img, (50, 50), 40, label)
        imgs.append(img.astype(int))
    for i in range(len(LABELS)):
        for j in range(i + 1, len(LABELS)):
            assert np.abs(imgs[i] - imgs[j]).sum(2).astype(bool).sum() > 100, (LABELS[i], LABELS[j])


def overlaps(a, b) -> bool:
    return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]


def labelled(boxes):
    out = []
    for i, b in enumerate(boxes):
        s = {k: 0.04 for k in LABELS}
        s[LABELS[i % len(LABELS)]] = 0.76
        out.append(Face(tuple(int(v) for v in b), LABELS[i % len(LABELS)], s, None))
    return out


def crowd(kind: str):
    """6-8 faces close to each other in a 640x480 frame."""
    if kind == "grid2x4":  # two rows of four, 10 px apart
        return [(150 + (i % 4) * 90, 150 + (i // 4) * 100, 80, 80) for i in range(8)]
    if kind == "grid2x3":
        return [(160 + (i % 3) * 110, 140 + (i // 3) * 120, 100, 100) for i in range(6)]
    if kind == "ring8":
        return [(int(320 + 170 * np.cos(a) - 40), int(240 + 150 * np.sin(a) - 40), 80, 80)
                for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    if kind == "row7":  # a group photo: one row, faces nearly touching
        return [(20 + i * 88, 200, 84, 84) for i in range(7)]
    seed = int(kind[len("cluster"):])  # faces of 60-110 px packed without overlap into the middle 420x320
    rng = np.random.RandomState(seed)
    n, boxes = 6 + seed % 3, []
    while len(boxes) < n:
        s = int(rng.randint(60, 111))
        b = (int(rng.randint(110, 530 - s)), int(rng.randint(80, 400 - s)), s, s)
        if all(not overlaps((b[0] - 8, b[1] - 8, s + 16, s + 16), o) for o in boxes):
            boxes.append(b)
    return boxes


CROWDS = ["grid2x4", "grid2x3", "ring8", "row7"] + ["cluster{}".format(s) for s in range(6)]


def check_layout(r, shape, boxes, lay, obstacles) -> None:
    H, W = shape[:2]
    assert len(lay.panels) == len(boxes)
    for i, p in enumerate(lay.panels):
        assert p[2] >= r.panel_size(r.scales[-1])[0] and p[0] >= 0 and p[1] >= 0
        assert p[0] + p[2] <= lay.canvas[1] and p[1] + p[3] <= lay.canvas[0]  # inside the canvas
        for j, q in enumerate(lay.panels[i + 1:]):
            assert not overlaps(p, q), ("panels overlap", i, p, q)
        for b in list(boxes) + list(obstacles):
            assert not overlaps(p, b), ("panel covers a face, tag or the HUD", i, p, b)
        if not lay.strip:
            assert p[0] + p[2] <= W and p[1] + p[3] <= H


@pytest.mark.parametrize("kind", CROWDS)
def test_panels_never_overlap_each_other_or_cover_faces(kind) -> None:
    r = Renderer(LABELS)
    boxes = crowd(kind)
    frame = np.random.RandomState(0).randint(0, 256, (480, 640, 3)).astype(np.uint8)
    out = r.draw(frame, labelled(boxes), fps=30.0, total_ms=20.0)
    lay = r.last_layout
    check_layout(r, frame.shape, boxes, lay, r.last_obstacles)
    # and the drawn image agrees: inside every face box (off the tags) the camera pixels are untouched
    tags = r.last_obstacles[1:]
    for x, y, w, h in boxes:
        inner = np.zeros((480, 640), bool)
        inner[y + 3:y + h - 2, x + 3:x + w - 2] = True
        for tx, ty, tw, th in tags:
            inner[max(0, ty - 2):max(0, ty + th + 3), max(0, tx - 2):max(0, tx + tw + 3)] = False
        assert np.array_equal(out[:480, :640][inner], frame[inner]), (kind, (x, y, w, h))
    if not lay.strip:  # most panels sit right beside their face (a crowded one may have to go further)
        gaps = [max(0, max(b[0] - (p[0] + p[2]), p[0] - (b[0] + b[2]), b[1] - (p[1] + p[3]), p[1] - (b[1] + b[3])))
                for p, b in zip(lay.panels, boxes)]
        assert np.median(gaps) <= r.NEAR, gaps


def test_panels_move_to_a_side_strip_when_nothing_fits() -> None:
    """Eight large faces spread over the whole frame leave no room: panels go beside the image, numbered."""
    r = Renderer(LABELS)
    boxes = [(20 + (i % 4) * 160, 40 + (i // 4) * 240, 120, 120) for i in range(8)]
    frame = np.full((480, 640, 3), 90, np.uint8)
    out = r.draw(frame, labelled(boxes))
    lay = r.last_layout
    assert lay.strip and out.shape[1] > 640 and out.shape[0] == 480
    check_layout(r, frame.shape, boxes, lay, r.last_obstacles)
    assert all(p[0] >= 640 for p in lay.panels)
    assert np.array_equal(out[:, 640:][0:2, 0:2], np.full((2, 2, 3), 32, np.uint8))  # the strip's background


def test_a_lone_face_gets_its_panel_on_the_right() -> None:
    r = Renderer(LABELS)
    boxes = [(20, 20, 100, 100), (130, 20, 100, 100)]  # right of face 1 is face 2
    lay = r.layout((480, 640, 3), boxes)
    check_layout(r, (480, 640, 3), boxes, lay, [])
    assert lay.panels[1][:2] == (236, 20) and lay.scale == 1.0  # face 2: right of its box, top-aligned


def test_video_sink_writes_all_frames(tmp_path) -> None:
    path = str(tmp_path / "out.avi")
    sink = VideoSink(path, fps=10)
    r = Renderer(LABELS)
    for i in range(5):
        sink.write(r.draw(np.full((240, 320, 3), 40 * i, np.uint8), faces()[:1]))
    assert not os.path.exists(path)  # only the .partial file until closed
    sink.close()
    cap = cv2.VideoCapture(path)
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 5


@pytest.mark.skipif(shutil.which("Xvfb") is None, reason="Xvfb not installed (apt-get install xvfb)")
def test_tk_window_shows_the_overlay_on_a_real_x_screen() -> None:
    """A Tk window on Xvfb: the X server's own framebuffer (read back as XWD) contains the annotated frame, pixel
    for pixel; closing the window ends show()."""
    try:
        import tkinter  # noqa: F401
    except ImportError:
        pytest.skip("tkinter not available in this Python")
    sys.path.insert(0, os.path.join(REPO, "benchmarks"))
    from gui_window import Xvfb

    frame = Renderer(LABELS).draw(np.random.RandomState(2).randint(0, 256, (240, 320, 3)).astype(np.uint8),
                                  faces()[:1])
    with Xvfb(size="640x480x24", wm=False) as x:
        old = os.environ.get("DISPLAY")
        os.environ["DISPLAY"] = x.display
        try:
            win = TkWindow("test")
            deadline, score = time.time() + 30, -1.0
            while time.time() < deadline:
                assert win.show(frame)
                screen = x.screen()
                score = float(cv2.minMaxLoc(cv2.matchTemplate(screen, frame, cv2.TM_SQDIFF))[0])
                if score == 0.0:  # found exactly
                    break
                time.sleep(0.2)
            assert score == 0.0, "the annotated frame is not on the X screen (best SQDIFF {})".format(score)
            assert win._photo.width() == 320 and win._photo.height() == 240
            win.close()
            assert not win.show(frame)
        finally:
            if old is None:
                os.environ.pop("DISPLAY", None)
            else:
                os.environ["DISPLAY"] = old


def test_committed_window_screenshot_exists() -> None:
    """docs/gui_window.png: the real window (benchmarks/gui_window.py), a title bar above a 640x480 frame."""
    img = cv2.imread(os.path.join(REPO, "docs", "gui_window.png"))
    assert img is not None and img.shape[1] >= 640 and img.shape[0] >= 480


def test_tk_window_without_display_says_how(monkeypatch) -> None:
    from ferry_robot.overlay import OverlayError

    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.raises(OverlayError, match="DISPLAY"):
        TkWindow()
