"""ROS-side logic that needs no ROS: Image conversion, bad images, head/torso controllers, the frame queue."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from ferry_robot.pipeline import BadFrame, check_frame
from ferry_robot.ros_node import (HeadConfig, HeadTracker, LatestQueue, NodeConfig, TorsoConfig, TorsoResponder,
                                  main_face)
from ferry_robot.rosimg import BadImage, bgr_to_image, image_to_bgr


def msg(img: np.ndarray, encoding: str, pad: int = 0) -> SimpleNamespace:
    h, w = img.shape[:2]
    ch = 1 if img.ndim == 2 else img.shape[2]
    rows = img.reshape(h, w * ch)
    rows = np.concatenate([rows, np.zeros((h, pad), np.uint8)], 1) if pad else rows
    return SimpleNamespace(height=h, width=w, encoding=encoding, step=w * ch + pad, data=rows.tobytes())


def test_image_encodings_round_trip() -> None:
    rng = np.random.RandomState(0)
    bgr = rng.randint(0, 256, (48, 64, 3)).astype(np.uint8)
    np.testing.assert_array_equal(image_to_bgr(msg(bgr, "bgr8")), bgr)
    np.testing.assert_array_equal(image_to_bgr(msg(bgr[:, :, ::-1].copy(), "rgb8", pad=8)), bgr)  # padded rows
    gray = bgr[:, :, 0].copy()
    np.testing.assert_array_equal(image_to_bgr(msg(gray, "mono8")), np.repeat(gray[:, :, None], 3, 2))
    rgba = np.concatenate([bgr[:, :, ::-1], np.full((48, 64, 1), 255, np.uint8)], 2)
    np.testing.assert_array_equal(image_to_bgr(msg(rgba, "rgba8")), bgr)
    out = bgr_to_image(bgr, SimpleNamespace, header="h")
    assert (out.encoding, out.height, out.width, out.step, out.header) == ("bgr8", 48, 64, 192, "h")
    np.testing.assert_array_equal(image_to_bgr(out), bgr)


def test_bad_images_are_rejected_with_a_reason() -> None:
    img = np.zeros((48, 64, 3), np.uint8)
    with pytest.raises(BadImage, match="unsupported encoding"):
        image_to_bgr(msg(img, "yuv422"))
    short = msg(img, "bgr8")
    short.data = short.data[:-10]
    with pytest.raises(BadImage, match="needs"):
        image_to_bgr(short)
    with pytest.raises(BadImage, match="empty"):
        image_to_bgr(SimpleNamespace(height=0, width=0, encoding="bgr8", step=0, data=b""))
    wrong = msg(img, "bgr8")
    wrong.width = 100  # header says wider than the data
    with pytest.raises(BadImage):
        image_to_bgr(wrong)


@pytest.mark.parametrize("frame,reason", [
    (None, "no image"),
    (np.zeros((0, 0, 3), np.uint8), "empty"),
    (np.zeros((480, 640, 3), np.float32), "dtype"),
    (np.zeros((480, 640, 5), np.uint8), "shape"),
    (np.zeros((10, 10, 3), np.uint8), "size"),
    ("not an image", "expected a numpy array"),
])
def test_check_frame_rejects(frame, reason) -> None:
    with pytest.raises(BadFrame, match=reason):
        check_frame(frame)


def test_check_frame_accepts_gray_and_bgra() -> None:
    assert check_frame(np.zeros((48, 64), np.uint8)).shape == (48, 64)
    assert check_frame(np.zeros((48, 64, 4), np.uint8)).shape == (48, 64, 3)


def test_head_steps_are_bounded_and_signed() -> None:
    cfg = HeadConfig(max_step=0.1, min_interval=0.0, deadband=0.05)
    head = HeadTracker(cfg)
    # face far right and low in a 640x480 image: pan right (negative), tilt down (negative), one bounded step
    pan, tilt = head.command((560, 400, 60, 60), 640, 480, now=0.0)
    assert pan == pytest.approx(-0.1) and tilt == pytest.approx(-0.1)
    assert head.command((290, 210, 60, 60), 640, 480, now=1.0) is None  # centred: dead band
    # a small error gives a step smaller than the bound, proportional to the angle
    head = HeadTracker(cfg)
    pan, tilt = head.command((350, 210, 60, 60), 640, 480, now=0.0)
    assert -0.1 < pan < 0 and tilt == 0.0
    # repeated commands never leave the joint limits
    head = HeadTracker(cfg)
    for t in range(100):
        out = head.command((0, 0, 60, 60), 640, 480, now=float(t))
        if out is None:
            break
        assert cfg.pan_min <= out[0] <= cfg.pan_max and cfg.tilt_min <= out[1] <= cfg.tilt_max
    assert head.position == [pytest.approx(cfg.pan_max), pytest.approx(cfg.tilt_max)]
    # rate limit
    head = HeadTracker(HeadConfig(min_interval=0.5))
    assert head.command((560, 400, 60, 60), 640, 480, now=0.0) is not None
    assert head.command((560, 400, 60, 60), 640, 480, now=0.2) is None


def test_torso_reacts_to_held_emotions_only() -> None:
    cfg = TorsoConfig(hold=1.0, min_interval=2.0, max_step=0.03)
    torso = TorsoResponder(cfg)
    assert torso.update("happy", 0.0) is None  # just seen
    assert torso.update("happy", 0.5) is None  # not held long enough
    h1 = torso.update("happy", 1.1)
    assert h1 == pytest.approx(cfg.base + 0.03)  # one bounded step towards base + up
    assert torso.update("happy", 2.0) is None  # cooldown
    assert torso.update("happy", 3.2) == pytest.approx(cfg.base + cfg.up)
    assert torso.update("happy", 6.0) is None  # at target: silent
    assert torso.update("sad", 6.1) is None
    assert torso.update("sad", 7.2) == pytest.approx(cfg.base + cfg.up - 0.03)
    assert cfg.min <= torso.target_for("fear") <= cfg.max


def test_queue_keeps_newest_and_never_blocks() -> None:
    q = LatestQueue(1)
    t0 = time.monotonic()
    for i in range(1000):
        q.put(i)
    assert time.monotonic() - t0 < 0.5
    assert q.get(0.01) == 999 and q.dropped == 999
    assert q.get(0.01) is None
    threading.Timer(0.05, q.put, args=("late",)).start()
    assert q.get(2.0) == "late"


def test_params_and_main_face() -> None:
    given = {"~image_topic": "/cam", "~threads": "1", "~torso_enabled": "false"}
    cfg = NodeConfig.from_params(lambda k, d: given.get(k, d))
    assert (cfg.image_topic, cfg.threads, cfg.torso_enabled, cfg.annotated_topic) == ("/cam", 1, False, "/imagesBack")
    assert (cfg.detector, cfg.detect_width, cfg.align) == ("yunet", -1, False)  # the bundle's YuNet, no alignment
    cfg = NodeConfig.from_params(lambda k, d: {"~detector": "haar", "~align": "true", "~detect_width": "640"}.get(k, d))
    assert (cfg.detector, cfg.detect_width, cfg.align) == ("haar", 640, True)
    with pytest.raises(ValueError, match="threads"):
        NodeConfig.from_params(lambda k, d: "many" if k == "~threads" else d)
    small = SimpleNamespace(box=(0, 0, 40, 40), track_id=1)
    big = SimpleNamespace(box=(100, 0, 90, 90), track_id=2)
    assert main_face([small, big], None) is big
    assert main_face([small, big], 1) is small  # keep following the same person
    assert main_face([], 1) is None
