"""An image's pixel size from its header, without decoding it (so a small file of 16000x16000 px is refused before
OpenCV allocates gigabytes for it).

:func:`image_size` reads PNG, JPEG, BMP, GIF, WebP, TIFF and PNM (PBM/PGM/PPM) headers and returns
``(format, width, height)``, or None when the bytes are none of these or the header is cut short. Python 3.8
compatible, standard library only.
"""

from __future__ import annotations

import struct
from typing import Optional, Tuple

Size = Tuple[str, int, int]
FORMATS = ("PNG", "JPEG", "BMP", "GIF", "WebP", "TIFF", "PNM")


def _png(d: bytes) -> Optional[Size]:
    if len(d) >= 24 and d[12:16] == b"IHDR":
        w, h = struct.unpack(">II", d[16:24])
        return "PNG", w, h
    return None


def _jpeg(d: bytes) -> Optional[Size]:
    i, n = 2, len(d)
    while i + 4 <= n:
        if d[i] != 0xFF:
            return None
        marker = d[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # SOI, TEM, RSTn: no length
            i += 2
            continue
        if marker == 0xD9:  # EOI before any frame header
            return None
        (length,) = struct.unpack(">H", d[i + 2:i + 4])
        if length < 2:
            return None
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # SOFn
            if i + 9 > n:
                return None
            h, w = struct.unpack(">HH", d[i + 5:i + 9])
            return "JPEG", w, h
        i += 2 + length
    return None


def _bmp(d: bytes) -> Optional[Size]:
    if len(d) < 26:
        return None
    (hdr,) = struct.unpack("<I", d[14:18])
    if hdr == 12:  # OS/2 BITMAPCOREHEADER
        w, h = struct.unpack("<HH", d[18:22])
        return "BMP", w, h
    w, h = struct.unpack("<ii", d[18:26])
    return "BMP", abs(w), abs(h)


def _gif(d: bytes) -> Optional[Size]:
    if len(d) < 10:
        return None
    w, h = struct.unpack("<HH", d[6:10])
    return "GIF", w, h


def _webp(d: bytes) -> Optional[Size]:
    chunk = d[12:16]
    if chunk == b"VP8 " and len(d) >= 30:
        w, h = struct.unpack("<HH", d[26:30])
        return "WebP", w & 0x3FFF, h & 0x3FFF
    if chunk == b"VP8L" and len(d) >= 25:
        b = d[21:25]
        w = 1 + (((b[1] & 0x3F) << 8) | b[0])
        h = 1 + (((b[3] & 0x0F) << 10) | (b[2] << 2) | ((b[1] & 0xC0) >> 6))
        return "WebP", w, h
    if chunk == b"VP8X" and len(d) >= 30:
        w = 1 + (d[24] | (d[25] << 8) | (d[26] << 16))
        h = 1 + (d[27] | (d[28] << 8) | (d[29] << 16))
        return "WebP", w, h
    return None


def _tiff(d: bytes) -> Optional[Size]:
    e = "<" if d[:2] == b"II" else ">"
    if len(d) < 8:
        return None
    (off,) = struct.unpack(e + "I", d[4:8])
    if off + 2 > len(d):
        return None
    (count,) = struct.unpack(e + "H", d[off:off + 2])
    w = h = None
    for k in range(count):
        p = off + 2 + 12 * k
        if p + 12 > len(d):
            return None
        tag, typ = struct.unpack(e + "HH", d[p:p + 4])
        if tag in (256, 257):
            if typ == 3:  # SHORT
                (v,) = struct.unpack(e + "H", d[p + 8:p + 10])
            elif typ == 4:  # LONG
                (v,) = struct.unpack(e + "I", d[p + 8:p + 12])
            else:
                return None
            if tag == 256:
                w = v
            else:
                h = v
        if w is not None and h is not None:
            return "TIFF", w, h
    return None


def _pnm(d: bytes) -> Optional[Size]:
    tokens = []
    i, n = 2, min(len(d), 4096)
    while len(tokens) < 2 and i < n:
        c = d[i:i + 1]
        if c == b"#":
            while i < n and d[i:i + 1] not in (b"\n", b"\r"):
                i += 1
        elif c.isspace():
            i += 1
        else:
            j = i
            while j < n and not d[j:j + 1].isspace() and d[j:j + 1] != b"#":
                j += 1
            if not d[i:j].isdigit():
                return None
            tokens.append(int(d[i:j]))
            i = j
    if len(tokens) < 2:
        return None
    return "PNM", tokens[0], tokens[1]


def image_size(data: bytes) -> Optional[Size]:
    """(format, width, height) from the header of an encoded image, or None (unknown format or cut short)."""
    d = bytes(data[:1 << 16]) if len(data) > (1 << 16) else bytes(data)
    try:
        if d[:8] == b"\x89PNG\r\n\x1a\n":
            return _png(d)
        if d[:2] == b"\xff\xd8":
            r = _jpeg(d)
            if r is None and len(data) > len(d):  # frame header after a large EXIF / ICC block
                r = _jpeg(bytes(data))
            return r
        if d[:2] == b"BM":
            return _bmp(d)
        if d[:6] in (b"GIF87a", b"GIF89a"):
            return _gif(d)
        if d[:4] == b"RIFF" and d[8:12] == b"WEBP":
            return _webp(d)
        if d[:4] in (b"II*\x00", b"MM\x00*"):
            return _tiff(bytes(data) if len(data) > len(d) else d)
        if len(d) > 2 and d[:1] == b"P" and d[1:2] in b"123456" and d[2:3].isspace():
            return _pnm(d)
    except struct.error:
        return None
    return None
