"""The rendered overlay: boxes, labels, bars, emoji; headless image/video output; the Tk window when possible."""

from __future__ import annotations

import os
import shutil
import subprocess
import time

import cv2
import numpy as np
import pytest

from ferry_robot import LABELS
from ferry_robot.overlay import COLORS, Renderer, TkWindow, VideoSink, draw_emoji, write_image
from ferry_robot.pipeline import Face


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


def test_panels_avoid_other_faces() -> None:
    r = Renderer(LABELS)
    boxes = [(20, 20, 100, 100), (130, 20, 100, 100)]  # right of face 1 is face 2
    px, py = r._place((480, 640, 3), boxes[0], [boxes[1]])
    pw, ph = r.panel_size()
    bx, by, bw, bh = boxes[1]
    assert px + pw <= bx or px >= bx + bw or py + ph <= by or py >= by + bh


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
def test_tk_window_shows_frames(tmp_path, monkeypatch) -> None:
    try:
        import tkinter  # noqa: F401
    except ImportError:
        pytest.skip("tkinter not available in this Python")
    display = ":{}".format(90 + os.getpid() % 50)
    xvfb = subprocess.Popen(["Xvfb", display, "-screen", "0", "800x600x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        monkeypatch.setenv("DISPLAY", display)
        for _ in range(50):
            try:
                win = TkWindow("test")
                break
            except Exception:
                time.sleep(0.1)
        else:
            pytest.fail("no Tk window on Xvfb {}".format(display))
        frame = Renderer(LABELS).draw(np.full((240, 320, 3), 90, np.uint8), faces()[:1])
        assert win.show(frame)
        assert win._photo.width() == 320 and win._photo.height() == 240
        win.close()
        assert not win.show(frame)
    finally:
        xvfb.terminate()
        xvfb.wait(5)


def test_tk_window_without_display_says_how(monkeypatch) -> None:
    from ferry_robot.overlay import OverlayError

    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.raises(OverlayError, match="DISPLAY"):
        TkWindow()
