"""Image sizes from headers (no decoding), so ferry-robot refuses a huge image before OpenCV allocates it."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from ferry_robot.compose import background, compose_frame, rotate_face
from ferry_robot.imagesize import image_size

IMG = np.random.RandomState(0).randint(0, 256, (37, 53, 3)).astype(np.uint8)


@pytest.mark.parametrize("ext,fmt", [(".png", "PNG"), (".jpg", "JPEG"), (".bmp", "BMP"), (".webp", "WebP"),
                                     (".tiff", "TIFF"), (".ppm", "PNM"), (".pgm", "PNM"), (".pbm", "PNM")])
def test_size_of_every_format_opencv_writes(ext, fmt) -> None:
    ok, buf = cv2.imencode(ext, IMG if ext not in (".pgm", ".pbm") else IMG[:, :, 0])
    assert ok
    assert image_size(buf.tobytes()) == (fmt, 53, 37)


def test_lossless_webp_and_gif_and_bigendian_tiff() -> None:
    ok, buf = cv2.imencode(".webp", IMG, [cv2.IMWRITE_WEBP_QUALITY, 101])  # VP8L
    assert image_size(buf.tobytes()) == ("WebP", 53, 37)
    gif = b"GIF89a" + struct.pack("<HH", 640, 480) + b"\0" * 20
    assert image_size(gif) == ("GIF", 640, 480)
    tiff = b"MM\0*" + struct.pack(">I", 8) + struct.pack(">H", 2) + struct.pack(">HHII", 256, 4, 1, 16000) + \
        struct.pack(">HHIHH", 257, 3, 1, 12000, 0) + b"\0" * 8
    assert image_size(tiff) == ("TIFF", 16000, 12000)


def test_jpeg_frame_header_after_a_large_exif_block() -> None:
    ok, buf = cv2.imencode(".jpg", IMG)
    data = buf.tobytes()
    app1 = b"\xff\xe1" + struct.pack(">H", 65000) + b"Exif\0\0" + b"\0" * (65000 - 8)
    big = data[:2] + app1 + app1 + data[2:]  # two 64 KB EXIF blocks before the SOF marker
    assert cv2.imdecode(np.frombuffer(big, np.uint8), cv2.IMREAD_COLOR).shape == IMG.shape
    assert image_size(big) == ("JPEG", 53, 37)


@pytest.mark.parametrize("data", [b"", b"\x89PNG\r\n\x1a\n\0\0", b"\xff\xd8\xff", b"BM12", b"hello world",
                                  b"P6 12", b"RIFF\0\0\0\0WEBPVP8 "])
def test_unknown_or_cut_headers_give_none(data) -> None:
    assert image_size(data) is None


def test_composed_faces_can_be_rotated() -> None:
    face = np.tile(np.arange(100, dtype=np.uint8)[None, :] * 2, (100, 1))
    rot, mask = rotate_face(face, 20)
    assert mask[50, 50] and not mask[0, 0] and not mask[99, 99]  # the square's corners keep the background
    crops = [face, face]
    f0, b0 = compose_frame(crops, np.random.RandomState(1), side=(100, 100))
    f1, b1 = compose_frame(crops, np.random.RandomState(1), side=(100, 100), angles=[20, -20])
    assert b0 == b1  # the same boxes: angles draw nothing from the random stream
    x, y, s, _ = b1[0]
    np.testing.assert_array_equal(f1[y:y + s, x:x + s, 0][mask], rot[mask])
    bg = background(np.random.RandomState(1))  # compose_frame draws the same background first
    np.testing.assert_array_equal(f1[y:y + s, x:x + s][~mask], bg[y:y + s, x:x + s][~mask])
    np.testing.assert_array_equal(f0[y:y + s, x:x + s, 0], face)  # upright: the face as it is
