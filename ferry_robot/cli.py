"""``ferry-robot``: run the emotion runtime on an image, a video file or a camera.

    ferry-robot [--model BUNDLE_DIR] (--image PATH | --video PATH | --camera N) [--json] [--show] [--out FILE]

``--json`` prints one JSON line per processed frame on stdout::

    {"frame": i, "faces": [{"box": [x, y, w, h], "label": name, "scores": {name: p}}],
     "timings_ms": {"detect": ms, "preprocess": ms, "classify": ms, "render": ms, "total": ms}}

``--out`` writes the annotated image (for --image) or video (.avi/.mp4, for --video/--camera); ``--show`` opens a
live Tk window. Without ``--model`` the committed release bundle ``models/release/current`` is used. Frames that
cannot be processed (empty, undecodable, wrong size or type) are skipped with a warning; logs go to stderr.

Exit status: 0 when at least one frame was processed, 1 when none could be, 2 for bad arguments or a missing or
invalid bundle / input.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from typing import Iterator, List, Optional, Tuple

import cv2
import numpy as np

log = logging.getLogger("ferry_robot.cli")

DEFAULT_BUNDLE = os.path.join("models", "release", "current")
_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class UsageError(Exception):
    """Bad input the user can fix; the message says how. Exit status 2."""


def default_bundle() -> str:
    """models/release/current, relative to the working directory, else to the source checkout."""
    for base in (os.getcwd(), _REPO):
        p = os.path.join(base, DEFAULT_BUNDLE)
        if os.path.isdir(p):
            return p
    raise UsageError("no --model given and no release bundle at {} (looked in {} and {}); pass --model BUNDLE_DIR "
                     "(a folder with model.onnx + manifest.json) or commit a release bundle at {}".format(
                         DEFAULT_BUNDLE, os.getcwd(), _REPO, DEFAULT_BUNDLE))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ferry-robot", description="Real-time multi-face emotion recognition.")
    p.add_argument("--model", metavar="BUNDLE_DIR", help="release bundle (default: {})".format(DEFAULT_BUNDLE))
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--image", metavar="PATH", help="one image file")
    src.add_argument("--video", metavar="PATH", help="a video file")
    src.add_argument("--camera", metavar="N", type=int, help="camera index (cv2.VideoCapture)")
    p.add_argument("--json", action="store_true", help="print one JSON line per frame on stdout")
    p.add_argument("--show", action="store_true", help="show a live Tk window (needs a display)")
    p.add_argument("--out", metavar="FILE", help="write the annotated image (--image) or video (.avi/.mp4)")
    p.add_argument("--threads", type=int, default=2, help="ONNX Runtime intra-op threads (default 2)")
    p.add_argument("--detect-every", type=int, default=None, metavar="K",
                   help="run the face cascade every K frames, tracking in between (default 1 for files, 3 live)")
    p.add_argument("--margin", type=float, default=None, help="crop margin per side, fraction of the face box")
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="stop after N frames")
    p.add_argument("--no-smooth", action="store_true", help="disable temporal smoothing of the scores")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


def _frames(args: argparse.Namespace) -> Iterator[Tuple[int, Optional[np.ndarray]]]:
    """(index, frame or None) for the chosen source; None marks an unreadable frame."""
    if args.image is not None:
        if not os.path.isfile(args.image):
            raise UsageError("--image {}: no such file".format(args.image))
        data = np.fromfile(args.image, dtype=np.uint8)
        yield 0, (cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None)
        return
    if args.video is not None:
        if not os.path.isfile(args.video):
            raise UsageError("--video {}: no such file".format(args.video))
        cap = cv2.VideoCapture(args.video)
        what = args.video
    else:
        cap = cv2.VideoCapture(args.camera)
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, 640)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, 480)
        what = "camera {}".format(args.camera)
    if not cap.isOpened():
        raise UsageError("cannot open {} with OpenCV (check the path / device index and the codec)".format(what))
    try:
        i = 0
        total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0) if args.video is not None else 0
        while True:
            ok, frame = cap.read()
            if not ok:
                if total and i < total:  # a corrupt frame inside the file: report it and try the next
                    yield i, None
                    i += 1
                    continue
                return
            yield i, frame
            i += 1
    finally:
        cap.release()


def run(args: argparse.Namespace) -> int:
    from ferry_robot.bundle import BundleError, load_bundle
    from ferry_robot.crop import CropPolicy
    from ferry_robot.detect import DetectConfig
    from ferry_robot.overlay import OverlayError, TkWindow, VideoSink, write_image
    from ferry_robot.pipeline import BadFrame, Pipeline

    model = args.model or default_bundle()
    try:
        bundle = load_bundle(model)
    except BundleError as e:
        raise UsageError("invalid bundle: {}".format(e))
    if args.out and args.image is not None and os.path.splitext(args.out)[1].lower() not in (
            ".png", ".jpg", ".jpeg", ".bmp"):
        raise UsageError("--out {}: an --image run writes an image; use .png or .jpg".format(args.out))
    live = args.camera is not None
    every = args.detect_every or (3 if live else 1)
    crop = CropPolicy() if args.margin is None else CropPolicy(margin=args.margin)
    pipe = Pipeline.from_bundle(bundle, threads=args.threads, detect=DetectConfig(every=every), crop=crop,
                                smooth=not args.no_smooth and args.image is None)
    log.info("bundle %s (%s), %d threads, detect every %d", bundle.name, bundle.root, args.threads, every)
    try:
        window = TkWindow("ferry-robot: {}".format(bundle.name)) if args.show else None
    except OverlayError as e:
        raise UsageError(str(e))
    sink = None
    if args.out and args.image is None:
        fps = 30.0
        if args.video is not None:
            cap = cv2.VideoCapture(args.video)
            fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
            cap.release()
        try:
            sink = VideoSink(args.out, fps)
        except OverlayError as e:
            raise UsageError(str(e))
    render = bool(args.out or args.show)
    done = skipped = 0
    t_start = time.perf_counter()
    try:
        for i, frame in _frames(args):
            if args.max_frames is not None and done + skipped >= args.max_frames:
                break
            try:
                res = pipe.process(frame, index=i, render=render)
            except BadFrame as e:
                skipped += 1
                log.warning("skipped frame %d: %s", i, e)
                continue
            done += 1
            if args.json:
                sys.stdout.write(json.dumps(res.to_json()) + "\n")
                sys.stdout.flush()
            if res.annotated is not None:
                if args.out and args.image is not None:
                    write_image(args.out, res.annotated)
                elif sink is not None:
                    sink.write(res.annotated)
                if window is not None and not window.show(res.annotated):
                    break
    except KeyboardInterrupt:
        log.info("interrupted")
    finally:
        if sink is not None:
            sink.close()
        if window is not None:
            window.close()
    dt = time.perf_counter() - t_start
    log.info("ferry-robot: %d frames processed, %d skipped, %.1f FPS", done, skipped, done / dt if dt > 0 else 0.0)
    if done == 0:
        log.error("no frame could be processed (%d skipped)", skipped)
        return 1
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    try:
        return run(args)
    except UsageError as e:
        log.error("%s", e)
        return 2


if __name__ == "__main__":
    sys.exit(main())
