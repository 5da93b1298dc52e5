"""``ferry-robot``: run the emotion runtime on an image, a video file or a camera.

    ferry-robot [--model BUNDLE_DIR] (--image PATH | --video PATH | --camera N | --check) [--json] [--show]
                [--out FILE] [--detector yunet|haar] [--align] [--tta none|flip|tencrop] ...

``--json`` prints one JSON line per processed frame on stdout::

    {"frame": i, "faces": [{"box": [x, y, w, h], "label": name, "scores": {name: p}}],
     "timings_ms": {"detect": ms, "preprocess": ms, "classify": ms, "render": ms, "total": ms}}

``--out`` writes the annotated image (for --image) or video (.avi/.mp4, for --video/--camera); ``--show`` opens a
live Tk window (for --image it stays up until closed with q, Esc or the window button). Without ``--model`` the
committed release bundle ``models/release/current`` is used. ``--detector`` picks YuNet (default; the bundle's
detector, else the copy vendored in ferry_robot/models/) or the paper's Haar cascade; YuNet falls back to Haar with
a warning where this OpenCV cannot run it. ``--check`` loads the bundle, its classifier (checked against the manifest
with a test call) and the detector, prints a JSON summary and exits: what a ship runs on the robot before it flips
``current``. Logs go to stderr.

Exit status: 0 when the run processed frames (a video's unreadable frames are skipped with a warning), 2 for bad
input of any kind — arguments, bundle, model, detector, an image that cannot be read, a video none of whose frames
can — always with one line naming the input and the fix, 1 for an unexpected internal error (one line; ``-v`` shows
the traceback).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from typing import Any, Dict, Iterator, List, Optional, Tuple

import cv2
import numpy as np

log = logging.getLogger("ferry_robot.cli")

from ferry_robot.bundlepath import DEFAULT_BUNDLE

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp")
VIDEO_EXTS = (".avi", ".mp4", ".mkv")
MAX_IMAGE_BYTES = 256 << 20  # an encoded image larger than this is refused before it is read


class UsageError(Exception):
    """Bad input the user can fix; the message names the input and says how. Exit status 2."""



def default_bundle() -> str:
    """The bundle to run when --model is not given (``ferry_robot.bundlepath.default_bundle``), as a UsageError."""
    from ferry_robot.bundlepath import NoBundle, default_bundle as find

    try:
        return find()
    except NoBundle as e:
        raise UsageError(str(e))


class _Parser(argparse.ArgumentParser):
    """argparse with its errors as one line and exit status 2 (the same as every other bad input)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        self.exit(2, "ferry-robot: error: {}\n".format(message))


def build_parser() -> argparse.ArgumentParser:
    from ferry_robot.detect import DETECTORS
    from ferry_robot.tta import MODES

    p = _Parser(prog="ferry-robot", description="Real-time multi-face emotion recognition.")
    p.add_argument("--model", metavar="BUNDLE_DIR", help="release bundle (default: {})".format(DEFAULT_BUNDLE))
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--image", metavar="PATH", help="one image file (PNG, JPEG, BMP, WebP, TIFF, PNM, GIF)")
    src.add_argument("--video", metavar="PATH", help="a video file")
    src.add_argument("--camera", metavar="N", type=int, help="camera index (cv2.VideoCapture)")
    src.add_argument("--check", action="store_true", help="load and check the bundle, its model and the detector, "
                     "print a JSON summary and exit")
    p.add_argument("--json", action="store_true", help="print one JSON line per frame on stdout")
    p.add_argument("--show", action="store_true", help="show a live Tk window (needs a display)")
    p.add_argument("--out", metavar="FILE", help="write the annotated image (--image: .png/.jpg/.bmp) or video "
                   "(.avi/.mp4/.mkv)")
    p.add_argument("--csv", metavar="FILE", help="--video/--camera: one row per face per frame (frame, time_s, "
                   "track_id, box, the 7 scores, label)")
    p.add_argument("--plot", metavar="PNG", help="--video/--camera: the emotions over time as a PNG chart")
    p.add_argument("--detector", choices=DETECTORS, default="yunet",
                   help="face detector: yunet (default: the bundle's, else the vendored file) or haar (the paper's)")
    p.add_argument("--detect-width", type=int, default=None, metavar="PX",
                   help="downscale frames wider than PX before detecting (default: the bundle's, else 320; "
                        "0 = full resolution)")
    p.add_argument("--align", action="store_true",
                   help="rotate each face so its eyes are level before classifying (YuNet landmarks)")
    p.add_argument("--tta", choices=MODES, default=None, help="test-time augmentation (default: the bundle's)")
    p.add_argument("--threads", type=int, default=2, help="ONNX Runtime intra-op threads (default 2)")
    p.add_argument("--detect-every", type=int, default=None, metavar="K",
                   help="run the detector every K frames, tracking in between (default 1 for files, 3 live)")
    p.add_argument("--margin", type=float, default=None, help="crop margin per side, fraction of the face box "
                   "(default: the bundle's crop policy)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="stop after N frames")
    p.add_argument("--no-smooth", action="store_true", help="disable temporal smoothing of the scores")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging (and tracebacks)")
    return p


# ---------------------------------------------------------------------- argument checks
def _same_file(a: str, b: str) -> bool:
    try:
        return os.path.exists(a) and os.path.exists(b) and os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def check_args(args: argparse.Namespace) -> None:
    """Raise UsageError listing every bad argument (each with its fix) before anything is loaded."""
    problems = []
    from ferry_robot.classifier import usable_cores

    cores = usable_cores()
    if not 1 <= args.threads <= cores:
        problems.append("--threads {}: give 1 to {} ONNX Runtime threads (the cores here; the Tiago++ budget is "
                        "2)".format(args.threads, cores))
    if args.detect_every is not None and args.detect_every < 1:
        problems.append("--detect-every {}: give K >= 1 (1 = detect on every frame, 3 = every third frame with "
                        "tracking in between)".format(args.detect_every))
    if args.max_frames is not None and args.max_frames < 1:
        problems.append("--max-frames {}: give N >= 1, or leave it out to process every frame".format(
            args.max_frames))
    if args.margin is not None and not -0.4 <= args.margin <= 1.0:
        problems.append("--margin {}: give a fraction of the face box in [-0.4, 1.0] per side (0 = the detector's "
                        "box)".format(args.margin))
    if args.detect_width is not None and args.detect_width < 0:
        problems.append("--detect-width {}: give a width in pixels, or 0 for full resolution".format(
            args.detect_width))
    if args.align and args.detector == "haar":
        problems.append("--align needs face landmarks, which only YuNet gives: drop --align or use --detector yunet")
    if args.camera is not None and args.camera < 0:
        problems.append("--camera {}: give a camera index >= 0".format(args.camera))
    for flag, path in (("--image", args.image), ("--video", args.video)):
        if path is None:
            continue
        if not os.path.exists(path):
            problems.append("{} {}: no such file; check the path".format(flag, path))
        elif os.path.isdir(path):
            problems.append("{} {}: is a folder; give one {} file inside it".format(
                flag, path, "image" if flag == "--image" else "video"))
        elif not os.path.isfile(path):  # a FIFO or a device: reading it would block or never end
            problems.append("{} {}: not a regular file (a pipe or a device); give an {} file".format(
                flag, path, "image" if flag == "--image" else "video"))
        elif not os.access(path, os.R_OK):
            problems.append("{} {}: not readable (permissions); fix them or copy the file".format(flag, path))
    if args.out:
        out = args.out
        ext = os.path.splitext(out)[1].lower()
        folder = os.path.dirname(os.path.abspath(out))
        src = args.image if args.image is not None else args.video
        if args.check:
            problems.append("--out {}: --check writes nothing; drop --out".format(out))
        elif args.image is not None and ext not in IMAGE_EXTS:
            problems.append("--out {}: an --image run writes an image; end the name in {}".format(
                out, "/".join(IMAGE_EXTS)))
        elif args.image is None and ext not in VIDEO_EXTS:
            problems.append("--out {}: a --video/--camera run writes a video; end the name in {}".format(
                out, "/".join(VIDEO_EXTS)))
        if os.path.isdir(out):
            problems.append("--out {}: is a folder; give a file name inside it".format(out))
        elif not os.path.isdir(folder):
            problems.append("--out {}: the folder {} does not exist; create it first".format(out, folder))
        elif not os.access(folder, os.W_OK):
            problems.append("--out {}: the folder {} is not writable".format(out, folder))
        if src is not None and _same_file(src, out):
            problems.append("--out {}: is the input file itself; write the annotated output to another file so the "
                            "input is kept".format(out))
    for flag, path, exts in (("--csv", args.csv, (".csv",)), ("--plot", args.plot, (".png",))):
        if path is None:
            continue
        if args.video is None and args.camera is None:
            problems.append("{} {}: needs --video or --camera (a table over time)".format(flag, path))
        elif os.path.splitext(path)[1].lower() not in exts:
            problems.append("{} {}: end the name in {}".format(flag, path, "/".join(exts)))
        elif os.path.isdir(path):
            problems.append("{} {}: is a folder; give a file name inside it".format(flag, path))
        elif not os.path.isdir(os.path.dirname(os.path.abspath(path))):
            problems.append("{} {}: the folder {} does not exist; create it first".format(
                flag, path, os.path.dirname(os.path.abspath(path))))
    if problems:
        raise UsageError("; ".join(problems))


# ---------------------------------------------------------------------- input
def read_image(path: str) -> np.ndarray:
    """Decode one image file, refusing (UsageError, naming the file) before decoding when its header says it is
    too large, and when it cannot be decoded."""
    from ferry_robot.imagesize import FORMATS, image_size
    from ferry_robot.pipeline import MAX_SIDE, MIN_SIDE

    size = os.path.getsize(path)
    if size == 0:
        raise UsageError("--image {}: the file is empty; give a PNG or JPEG photograph".format(path))
    if size > MAX_IMAGE_BYTES:
        raise UsageError("--image {}: {} MB is larger than the {} MB an image may have; downscale it".format(
            path, size >> 20, MAX_IMAGE_BYTES >> 20))
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise UsageError("--image {}: cannot be read ({})".format(path, e.strerror or e))
    head = image_size(data.tobytes()[:1 << 16] if data.size > (1 << 16) else data.tobytes())
    if head is None and data.size > (1 << 16) and data[:2].tobytes() in (b"\xff\xd8", b"II", b"MM"):
        head = image_size(data.tobytes())
    if head is None:
        raise UsageError("--image {}: not an image this runtime reads (its header is none of {}); convert it to "
                         "PNG or JPEG".format(path, ", ".join(FORMATS)))
    fmt, w, h = head
    if max(w, h) > MAX_SIDE or min(w, h) < MIN_SIDE:
        raise UsageError("--image {}: {} of {}x{} px; sides must be {}..{} px — {} it first (not decoded)".format(
            path, fmt, w, h, MIN_SIDE, MAX_SIDE, "downscale" if max(w, h) > MAX_SIDE else "use a larger image or "
            "upscale"))
    img = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if img is None:
        raise UsageError("--image {}: OpenCV cannot decode this {} file (damaged or truncated?); re-save it as PNG "
                         "or JPEG".format(path, fmt))
    return img


def _frames(args: argparse.Namespace) -> Iterator[Tuple[int, Optional[np.ndarray]]]:
    """(index, frame or None) of the video or camera; None marks an unreadable frame."""
    if args.video is not None:
        cap = cv2.VideoCapture(args.video)
        what = "--video {}".format(args.video)
    else:
        cap = cv2.VideoCapture(args.camera)
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, 640)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, 480)
        what = "--camera {}".format(args.camera)
    if not cap.isOpened():
        cap.release()
        raise UsageError("{}: OpenCV cannot open it (check the path / device index; for a file, that it plays: "
                         "re-encode it as MJPG .avi or H.264 .mp4)".format(what))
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


# ---------------------------------------------------------------------- the run
def _load(args: argparse.Namespace) -> Tuple[Any, Any]:
    """(bundle, pipeline), every load error as a UsageError naming the file and the fix."""
    from ferry_robot.bundle import BundleError, load_bundle
    from ferry_robot.classifier import ClassifierError
    from ferry_robot.detect import DetectorError
    from ferry_robot.pipeline import Pipeline, detect_config

    model = args.model or default_bundle()
    if not os.path.isdir(model):
        raise UsageError("--model {}: {}; give a release bundle folder (model.onnx + manifest.json)".format(
            model, "is a file, not a folder" if os.path.exists(model) else "no such folder"))
    try:
        bundle = load_bundle(model)
    except BundleError as e:
        raise UsageError("--model: invalid bundle: {}".format(e))
    live = args.camera is not None
    every = args.detect_every or (3 if live else 1)
    overrides = {"every": every}
    if args.detect_width is not None:
        overrides["detect_width"] = args.detect_width
    try:
        det_cfg = detect_config(bundle, args.detector, **overrides)
        crop = bundle.crop_policy(align=args.align, margin=args.margin)  # the bundle's, --margin overriding
        pipe = Pipeline.from_bundle(bundle, threads=args.threads, detect=det_cfg, crop=crop,
                                    smooth=not args.no_smooth and args.image is None, tta=args.tta)
    except ClassifierError as e:
        raise UsageError("--model {}: {}".format(model, e))
    except DetectorError as e:
        raise UsageError("--detector {}: {}".format(args.detector, e))
    if args.align and pipe.detector.name != "yunet":
        log.warning("--align: the Haar fallback gives no landmarks; faces are not aligned")
    log.info("bundle %s (%s), detector %s, %d threads, detect every %d, tta %s, align %s", bundle.name, bundle.root,
             pipe.detector.name, args.threads, every, pipe.classifier.tta, "on" if args.align else "off")
    return bundle, pipe


def run_check(args: argparse.Namespace) -> int:
    bundle, pipe = _load(args)
    d = {"bundle": bundle.root, "name": bundle.name, "model_sha256": bundle.manifest["model"]["sha256"],
         "labels": list(bundle.labels), "output_kind": bundle.output_kind, "tta": pipe.classifier.tta,
         "detector": pipe.detector.describe, "files": bundle.files, "ok": True}
    sys.stdout.write(json.dumps(d) + "\n")
    return 0


def run(args: argparse.Namespace) -> int:
    from ferry_robot.api import face_rows, plot_emotions, write_csv
    from ferry_robot.overlay import OverlayError, TkWindow, VideoSink, write_image
    from ferry_robot.pipeline import MAX_SIDE, MIN_SIDE, BadFrame

    check_args(args)
    if args.check:
        return run_check(args)
    frame0 = read_image(args.image) if args.image is not None else None  # a bad image fails before the model loads
    bundle, pipe = _load(args)
    pipe.warmup(frame0.shape if frame0 is not None else (480, 640, 3))
    try:
        window = TkWindow("ferry-robot: {}".format(bundle.name)) if args.show else None
    except OverlayError as e:
        raise UsageError("--show: {}".format(e))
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
            raise UsageError("--out {}: {}".format(args.out, e))
    render = bool(args.out or args.show)
    rows = []  # type: List[Dict[str, Any]]
    fps_in = 30.0
    if args.video is not None:
        cap = cv2.VideoCapture(args.video)
        fps_in = cap.get(cv2.CAP_PROP_FPS) or 30.0
        cap.release()
    done = skipped = 0
    first_problem = None  # type: Optional[str]
    t_start = time.perf_counter()
    frames = iter([(0, frame0)]) if frame0 is not None else _frames(args)
    try:
        for i, frame in frames:
            if args.max_frames is not None and done + skipped >= args.max_frames:
                break
            try:
                res = pipe.process(frame, index=i, render=render)
            except BadFrame as e:
                if args.image is not None:
                    raise UsageError("--image {}: {}; give a photograph of {}..{} px per side".format(
                        args.image, e, MIN_SIDE, MAX_SIDE))
                skipped += 1
                first_problem = first_problem or "frame {}: {}".format(i, e)
                log.warning("skipped frame %d: %s", i, e)
                continue
            done += 1
            if args.csv or args.plot:
                rows += face_rows(res, fps_in, pipe.labels)
            if args.json:
                sys.stdout.write(json.dumps(res.to_json()) + "\n")
                sys.stdout.flush()
            if res.annotated is not None:
                try:
                    if args.out and args.image is not None:
                        write_image(args.out, res.annotated)
                    elif sink is not None:
                        sink.write(res.annotated)
                except (OSError, OverlayError) as e:
                    raise UsageError("--out {}: cannot write it ({}); check the folder and the free space".format(
                        args.out, getattr(e, "strerror", None) or e))
                if window is not None and not window.show(res.annotated):
                    break
        if window is not None and args.image is not None and done:
            window.wait()
    except KeyboardInterrupt:
        log.info("interrupted")
    finally:
        if sink is not None:
            try:
                sink.close()
            except OSError as e:
                log.error("--out %s: cannot finish the video (%s)", args.out, e)
        if window is not None:
            window.close()
    if done and (args.csv or args.plot):
        try:
            if args.csv:
                write_csv(args.csv, rows, pipe.labels)
            if args.plot:
                plot_emotions(rows, pipe.labels, args.plot)
        except (OSError, OverlayError) as e:
            raise UsageError("--csv/--plot: cannot write ({}); check the folder and the free space".format(e))
        log.info("ferry-robot: %d face rows -> %s", len(rows), ", ".join(p for p in (args.csv, args.plot) if p))
    dt = time.perf_counter() - t_start
    log.info("ferry-robot: %d frames processed, %d skipped, %.1f FPS", done, skipped, done / dt if dt > 0 else 0.0)
    if done == 0:
        what = "--video {}".format(args.video) if args.video is not None else "--camera {}".format(args.camera)
        if skipped:
            raise UsageError("{}: none of its {} frames could be processed (first: {}); check that the file plays "
                             "and re-encode it (MJPG .avi or H.264 .mp4)".format(what, skipped, first_problem))
        raise UsageError("{}: no frame could be read; check that it plays (re-encode it as MJPG .avi or H.264 .mp4)"
                         " or that the camera delivers images".format(what))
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
    except Exception as e:  # never a traceback for the user; -v shows it
        log.error("internal error: %s: %s (re-run with -v for the traceback and report it)", type(e).__name__, e,
                  exc_info=args.verbose)
        return 1


if __name__ == "__main__":
    sys.exit(main())
