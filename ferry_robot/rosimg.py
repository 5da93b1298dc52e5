"""sensor_msgs/Image <-> numpy without cv_bridge (Debian ships no cv_bridge for Python 3).

Works on any object with the Image fields (``height``, ``width``, ``encoding``, ``step``, ``data``), so it is tested
without ROS. Supported encodings: bgr8, rgb8, bgra8, rgba8, mono8, 8UC1, 8UC3, 8UC4 (the Xtion publishes rgb8).
A message whose encoding is not supported or whose data does not match its size raises :class:`BadImage`.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

# encoding -> (channels, conversion to BGR or None)
_ENCODINGS = {
    "bgr8": (3, None),
    "8UC3": (3, None),
    "rgb8": (3, cv2.COLOR_RGB2BGR),
    "bgra8": (4, cv2.COLOR_BGRA2BGR),
    "8UC4": (4, cv2.COLOR_BGRA2BGR),
    "rgba8": (4, cv2.COLOR_RGBA2BGR),
    "mono8": (1, cv2.COLOR_GRAY2BGR),
    "8UC1": (1, cv2.COLOR_GRAY2BGR),
}


class BadImage(ValueError):
    """A sensor_msgs/Image that cannot be decoded; the message says why."""


def image_to_bgr(msg: Any) -> np.ndarray:
    """sensor_msgs/Image -> BGR uint8 (H, W, 3) (a copy; honours row padding in ``step``)."""
    enc = msg.encoding
    if enc not in _ENCODINGS:
        raise BadImage("unsupported encoding {!r}; supported: {}".format(enc, ", ".join(sorted(_ENCODINGS))))
    ch, conv = _ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        raise BadImage("empty image ({}x{})".format(w, h))
    if step < w * ch:
        raise BadImage("step {} is smaller than width {} x {} channels".format(step, w, ch))
    data = msg.data
    buf = np.frombuffer(data if isinstance(data, (bytes, bytearray)) else bytes(data), dtype=np.uint8)
    if buf.size < step * h:
        raise BadImage("data has {} bytes, {}x{} {} with step {} needs {}".format(buf.size, w, h, enc, step, step * h))
    rows = buf[:step * h].reshape(h, step)[:, :w * ch]
    img = rows.reshape(h, w, ch) if ch > 1 else rows.reshape(h, w)
    return cv2.cvtColor(img, conv) if conv is not None else img.copy()


def bgr_to_image(img: np.ndarray, msg_type: Any, header: Any = None) -> Any:
    """BGR uint8 (H, W, 3) -> a ``msg_type`` (sensor_msgs.msg.Image) with encoding bgr8 and the given header."""
    img = np.ascontiguousarray(img, dtype=np.uint8)
    if img.ndim != 3 or img.shape[2] != 3:
        raise BadImage("expected an HxWx3 BGR image, got shape {}".format(img.shape))
    m = msg_type()
    if header is not None:
        m.header = header
    m.height, m.width = int(img.shape[0]), int(img.shape[1])
    m.encoding = "bgr8"
    m.is_bigendian = 0
    m.step = int(img.shape[1] * 3)
    m.data = img.tobytes()
    return m
