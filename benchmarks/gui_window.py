"""Screenshot of the real ``ferry-robot --show`` Tk window under Xvfb (docs/gui_window.png).

    FER2013_DIR=../shared/data/fer2013 python benchmarks/gui_window.py [--model models/release/current]
        [--faces 6] [--out docs/gui_window.png]

A 640x480 frame is composed from real FER2013 test faces (close together, so the panel layout has work to do),
``ferry-robot --image FRAME --show`` is started on a private Xvfb display (with ``twm`` for a title bar when it is
installed), and the X server's own framebuffer (``Xvfb -fbdir``, an XWD file) is read once the window is up: the
PNG is what the window shows, not the headless overlay. Every process started here is stopped by its PID.

Also imported by tests/test_robot_overlay.py (:class:`Xvfb`, :func:`read_xwd`). Python 3.8, numpy + opencv.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from typing import List, Optional

import cv2
import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def read_xwd(path: str) -> np.ndarray:
    """An XWD file (X Window Dump, as ``Xvfb -fbdir`` keeps its screen) of depth 24/32 -> BGR uint8 (H, W, 3)."""
    with open(path, "rb") as f:
        data = f.read()
    fields = struct.unpack(">25I", data[:100])
    header_size, version, _fmt, depth, width, height = fields[:6]
    byte_order, bits_per_pixel, bytes_per_line, ncolors = fields[7], fields[11], fields[12], fields[19]
    if version != 7 or bits_per_pixel != 32 or depth not in (24, 32):
        raise ValueError("{}: XWD version {} with {} bpp / depth {}; expected version 7, 32 bpp, depth 24".format(
            path, version, bits_per_pixel, depth))
    start = header_size + 12 * ncolors
    px = np.frombuffer(data, np.uint8, count=bytes_per_line * height, offset=start).reshape(height, bytes_per_line)
    px = px[:, :4 * width].reshape(height, width, 4)
    if byte_order == 0:  # LSBFirst: B, G, R, X in memory
        return np.ascontiguousarray(px[:, :, :3])
    return np.ascontiguousarray(px[:, :, 3:0:-1])  # MSBFirst: X, R, G, B


class Xvfb(object):
    """A private X display whose screen can be read back (``screen()``); started and stopped by PID."""

    def __init__(self, size: str = "1024x768x24", wm: bool = True) -> None:
        if shutil.which("Xvfb") is None:
            raise RuntimeError("Xvfb is not installed (apt-get install xvfb)")
        self.dir = tempfile.mkdtemp(prefix="ferry-xvfb-")
        self.procs = []  # type: List[subprocess.Popen]
        for n in range(90 + os.getpid() % 100, 300):
            if not os.path.exists("/tmp/.X{}-lock".format(n)) and not os.path.exists("/tmp/.X11-unix/X{}".format(n)):
                break
        self.display = ":{}".format(n)
        self.procs.append(subprocess.Popen(["Xvfb", self.display, "-screen", "0", size, "-fbdir", self.dir, "-br",
                                            "-nocursor", "-nolisten", "tcp"], stdout=subprocess.DEVNULL,
                                           stderr=subprocess.DEVNULL))
        deadline = time.time() + 20
        while not os.path.exists(os.path.join(self.dir, "Xvfb_screen0")) or not os.path.exists(
                "/tmp/.X11-unix/X{}".format(n)):
            if time.time() > deadline or self.procs[0].poll() is not None:
                self.stop()
                raise RuntimeError("Xvfb {} did not start".format(self.display))
            time.sleep(0.1)
        if wm and shutil.which("twm"):  # a title bar; windows placed without asking (no one is there to click)
            rc = os.path.join(self.dir, "twmrc")
            with open(rc, "w") as f:
                f.write("RandomPlacement\nUsePPosition \"on\"\nNoGrabServer\nBorderWidth 1\n" + "".join(
                    '{} "fixed"\n'.format(k) for k in ("TitleFont", "ResizeFont", "MenuFont", "IconFont",
                                                         "IconManagerFont")))
            self.procs.append(subprocess.Popen(["twm", "-f", rc], env=self.env(), stdout=subprocess.DEVNULL,
                                               stderr=subprocess.DEVNULL))
            time.sleep(1.0)

    def env(self) -> dict:
        e = dict(os.environ)
        e["DISPLAY"] = self.display
        return e

    def screen(self) -> np.ndarray:
        return read_xwd(os.path.join(self.dir, "Xvfb_screen0"))

    def stop(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
        self.procs = []
        shutil.rmtree(self.dir, ignore_errors=True)

    def __enter__(self) -> "Xvfb":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def window_region(screen: np.ndarray, background: np.ndarray) -> Optional[tuple]:
    """Bounding box (x, y, w, h) of what differs from the empty screen, or None."""
    diff = np.any(screen != background, axis=2)
    ys, xs = np.nonzero(diff)
    if len(xs) == 0:
        return None
    return int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)


def compose(n_faces: int, seed: int) -> np.ndarray:
    sys.path.insert(0, REPO)
    from ferry_robot.compose import compose_frame, fer_dir, load_faces

    root = fer_dir()
    if root is None:
        raise SystemExit("error: set FER2013_DIR to the FER2013 folder (the frame is composed from its test faces)")
    from ferry_robot.detect import iou, make_detector

    faces = load_faces(root, "test", per_class=4, seed=5)
    det = make_detector()
    for s in range(seed, seed + 100):  # the first frame whose every face the default detector finds
        rng = np.random.RandomState(s)
        idx = rng.choice(len(faces), n_faces, replace=False)
        frame, boxes = compose_frame([faces[i][0] for i in idx], rng, side=(90, 120), size=(480, 640))
        found = det.detect(frame)
        if len(found) == n_faces and all(max(iou(b, f) for f in found) > 0.4 for b in boxes):
            return frame
    raise SystemExit("error: no composed frame with all {} faces found in 100 tries".format(n_faces))


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default=os.path.join(REPO, "models", "release", "current"))
    p.add_argument("--faces", type=int, default=6)
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--image", help="use this image instead of a composed frame")
    p.add_argument("--out", default=os.path.join(REPO, "docs", "gui_window.png"))
    p.add_argument("--timeout", type=float, default=90.0)
    args = p.parse_args(argv)
    tmp = tempfile.mkdtemp(prefix="ferry-gui-")
    src = args.image or os.path.join(tmp, "frame.png")
    if not args.image:
        cv2.imwrite(src, compose(args.faces, args.seed))
    with Xvfb() as x:
        empty = x.screen()
        cmd = [sys.executable, "-m", "ferry_robot.cli", "--model", args.model, "--image", src, "--show"]
        app = subprocess.Popen(cmd, cwd=REPO, env=x.env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            deadline, last, stable = time.time() + args.timeout, None, 0
            while time.time() < deadline and app.poll() is None:
                time.sleep(0.5)
                shot = x.screen()
                region = window_region(shot, empty)
                if region is not None and region[2] >= 640 and region[3] >= 480:
                    stable = stable + 1 if last is not None and np.array_equal(shot, last) else 0
                    last = shot
                    if stable >= 2:
                        break
            else:
                err = app.stderr.read().decode(errors="replace") if app.poll() is not None else ""
                raise SystemExit("error: no ferry-robot window appeared within {:.0f} s (exit {}): {}".format(
                    args.timeout, app.poll(), err.strip()[-2000:]))
            rx, ry, rw, rh = window_region(last, empty)
            out = last[ry:ry + rh, rx:rx + rw]
        finally:
            if app.poll() is None:
                app.send_signal(signal.SIGTERM)
                app.wait(10)
    tmp_out = args.out + ".partial.png"
    cv2.imwrite(tmp_out, out, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    os.replace(tmp_out, args.out)
    shutil.rmtree(tmp, ignore_errors=True)
    print("wrote {} ({}x{} px: the ferry-robot window on Xvfb {})".format(args.out, out.shape[1], out.shape[0],
                                                                         x.display), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
