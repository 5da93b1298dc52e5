"""The ferry-robot CLI: JSON lines, image/video output, the default bundle, the detector choice, and the table of
bad inputs: each gives exit status 2 and one line naming the input and the fix, never a traceback."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest

from ferry_robot import LABELS
from ferry_robot import bundlepath, cli
from ferry_robot.compose import compose_frame
from robot_helpers import (GRACE, TINY_BUNDLE, detectable_face, fer_faces, make_bundle, match, need_yunet,
                           single_face_frame)

TIMINGS = {"detect", "preprocess", "classify", "render", "total"}


def lines(out: str):
    return [json.loads(line) for line in out.splitlines() if line.strip()]


def check_line(d, frame: int) -> None:
    assert set(d) == {"frame", "faces", "timings_ms"} and d["frame"] == frame
    assert set(d["timings_ms"]) == TIMINGS
    assert all(v >= 0 for v in d["timings_ms"].values())
    assert d["timings_ms"]["total"] >= d["timings_ms"]["detect"]
    for f in d["faces"]:
        assert set(f) == {"box", "label", "scores"}
        assert len(f["box"]) == 4 and all(isinstance(v, int) for v in f["box"])
        assert list(f["scores"]) == list(LABELS) and f["label"] in LABELS
        assert abs(sum(f["scores"].values()) - 1.0) < 1e-3
        assert f["label"] == max(f["scores"], key=f["scores"].get)


def test_image_json_and_annotated_output(tmp_path, capsys) -> None:
    faces = fer_faces()
    rng = np.random.RandomState(3)
    frame, gt = compose_frame([faces[i][0] for i in rng.choice(len(faces), 4, replace=False)], rng)
    src, out = str(tmp_path / "in.png"), str(tmp_path / "out.png")
    cv2.imwrite(src, frame)
    rc = cli.main(["--model", TINY_BUNDLE, "--image", src, "--json", "--out", out])
    assert rc == 0
    (d,) = lines(capsys.readouterr().out)
    check_line(d, 0)
    found = [tuple(f["box"]) for f in d["faces"]]
    assert len(found) >= 2 and len(match(gt, found)) == len(found)  # every reported face is a real face
    annotated = cv2.imread(out)
    assert annotated.shape == frame.shape and np.abs(annotated.astype(int) - frame).sum() > 0


def test_video_one_line_per_frame(tmp_path, capsys) -> None:
    crop = detectable_face()
    src = str(tmp_path / "in.avi")
    w = cv2.VideoWriter(src, cv2.VideoWriter_fourcc(*"MJPG"), 10, (640, 480))
    for t in range(6):
        w.write(single_face_frame(crop, (200 + 5 * t, 150))[0])
    w.release()
    out = str(tmp_path / "out.avi")
    rc = cli.main(["--model", TINY_BUNDLE, "--video", src, "--json", "--out", out, "--detect-every", "2"])
    assert rc == 0
    ds = lines(capsys.readouterr().out)
    assert [d["frame"] for d in ds] == list(range(6))
    for d in ds:
        check_line(d, d["frame"])
        assert len(d["faces"]) == 1
    cap = cv2.VideoCapture(out)
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 6


def test_missing_inputs_exit_2_with_the_fix(tmp_path, monkeypatch, caplog) -> None:
    assert cli.main(["--model", TINY_BUNDLE, "--image", str(tmp_path / "nope.png")]) == 2
    assert "no such file" in caplog.text
    monkeypatch.chdir(str(tmp_path))
    monkeypatch.setattr(bundlepath, "_REPO", str(tmp_path))
    monkeypatch.setattr(bundlepath, "PACKAGED_BUNDLE", str(tmp_path / "no-wheel-bundle"))
    monkeypatch.delenv("FERRY_BUNDLE", raising=False)
    img = str(tmp_path / "x.png")
    cv2.imwrite(img, np.zeros((64, 64, 3), np.uint8))
    assert cli.main(["--image", img]) == 2
    assert os.path.join("models", "release", "current") in caplog.text and "--model" in caplog.text
    assert cli.main(["--model", str(tmp_path), "--image", img]) == 2
    assert "manifest.json" in caplog.text
    with pytest.raises(SystemExit):
        cli.main(["--model", TINY_BUNDLE])  # no source: argparse error


def test_default_bundle_order_env_then_checkout_then_the_wheels_own(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(str(tmp_path))
    monkeypatch.setattr(bundlepath, "_REPO", str(tmp_path / "checkout"))
    packed = tmp_path / "site" / "release"
    packed.mkdir(parents=True)
    (packed / "manifest.json").write_text("{}")
    monkeypatch.setattr(bundlepath, "PACKAGED_BUNDLE", str(packed))
    monkeypatch.delenv("FERRY_BUNDLE", raising=False)
    assert cli.default_bundle() == str(packed)  # an installed wheel with no checkout around it
    current = tmp_path / "models" / "release" / "current"
    current.mkdir(parents=True)
    assert cli.default_bundle() == os.path.join(str(tmp_path), "models", "release", "current")
    monkeypatch.setenv("FERRY_BUNDLE", "/some/bundle")
    assert cli.default_bundle() == "/some/bundle"


def test_detector_choice_and_check(tmp_path, capsys) -> None:
    need_yunet()
    for det in ("yunet", "haar"):
        assert cli.main(["--model", TINY_BUNDLE, "--image", GRACE, "--json", "--detector", det]) == 0
        (d,) = lines(capsys.readouterr().out)
        check_line(d, 0)
        assert len(d["faces"]) == 1
    assert cli.main(["--model", TINY_BUNDLE, "--image", GRACE, "--json", "--align", "--tta", "flip"]) == 0
    (d,) = lines(capsys.readouterr().out)
    assert len(d["faces"]) == 1
    b = make_bundle(tmp_path / "b", detector=True)
    assert cli.main(["--model", b, "--check"]) == 0
    (c,) = lines(capsys.readouterr().out)
    assert c["ok"] and c["detector"]["name"] == "yunet" and c["detector"]["file"] == "face_detection_yunet_2023mar.onnx"
    assert c["files"] == ["model.onnx", "face_detection_yunet_2023mar.onnx", "face_detection_yunet_2023mar.LICENSE",
                          "manifest.json"]


# ---------------------------------------------------------------------- the table of bad inputs
def _png(path, w: int, h: int) -> str:
    cv2.imwrite(str(path), np.random.RandomState(0).randint(0, 256, (h, w, 3)).astype(np.uint8))
    return str(path)


def _huge_png(path) -> str:
    """A valid 16000x16000 1-bit PNG of ~32 KB: decoded it would be 768 MB of BGR."""
    import struct
    import zlib

    w = h = 16000

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    comp = zlib.compressobj(9)
    row = b"\0" * (1 + w // 8)
    idat = b"".join(comp.compress(row) for _ in range(h)) + comp.flush()
    data = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 1, 0, 0, 0, 0)) + chunk(b"IDAT", idat)
            + chunk(b"IEND", b""))
    with open(str(path), "wb") as f:
        f.write(data)
    return str(path)


def _truncated_png(path) -> str:
    ok, buf = cv2.imencode(".png", np.random.RandomState(1).randint(0, 256, (200, 200, 3)).astype(np.uint8))
    with open(str(path), "wb") as f:
        f.write(buf.tobytes()[:3000])
    return str(path)


def _bytes(path, data: bytes) -> str:
    with open(str(path), "wb") as f:
        f.write(data)
    return str(path)


def _encoded(path, ext: str) -> str:
    ok, buf = cv2.imencode(ext, np.full((64, 64, 3), 100, np.uint8))
    return _bytes(path, buf.tobytes())


def _video(path, size, n: int = 4) -> str:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, size)
    for i in range(n):
        w.write(np.full((size[1], size[0], 3), 40 * i, np.uint8))
    w.release()
    return str(path)


def _fifo(path):
    os.mkfifo(str(path))
    return str(path)


def _bundle(edit=None, **kw):
    return lambda t: make_bundle(t / "bundle", edit=edit, **kw)


def _tamper(name: str, **kw):
    def build(t):
        b = make_bundle(t / "bundle", **kw)
        with open(os.path.join(b, name), "r+b") as f:
            f.seek(200)
            f.write(b"\xff\xfe\xfd")
        return b
    return build


def _remove(name: str, **kw):
    def build(t):
        b = make_bundle(t / "bundle", **kw)
        os.remove(os.path.join(b, name))
        return b
    return build


IMG = lambda t: _png(t / "ok.png", 320, 240)  # noqa: E731
YUNET = "face_detection_yunet_2023mar.onnx"

# (id, argv builder (tmp_path -> list of arguments; "--model TINY" is added unless --model is given), exit, fragment)
BAD_INPUTS = [
    ("image-missing", lambda t: ["--image", str(t / "nope.png")], 2, "nope.png: no such file; check the path"),
    ("image-is-a-folder", lambda t: ["--image", str(t)], 2, "is a folder; give one image file inside it"),
    ("image-empty", lambda t: ["--image", _bytes(t / "e.jpg", b"")], 2, "the file is empty"),
    ("image-garbage", lambda t: ["--image", _bytes(t / "g.png", b"this is not a png" * 10)], 2,
     "g.png: not an image this runtime reads"),
    ("image-unknown-format", lambda t: ["--image", _encoded(t / "x.hdr", ".hdr")], 2, "convert it to PNG or JPEG"),
    ("image-truncated", lambda t: ["--image", _truncated_png(t / "cut.png")], 2,
     "cut.png: OpenCV cannot decode this PNG file"),
    ("image-16000px", lambda t: ["--image", _huge_png(t / "huge.png")], 2, "PNG of 16000x16000 px; sides must be "
     "32..8192 px — downscale it first (not decoded)"),
    ("image-8px", lambda t: ["--image", _png(t / "tiny.png", 8, 8)], 2, "PNG of 8x8 px; sides must be 32..8192"),
    ("out-is-the-input", lambda t: ["--image", IMG(t), "--out", str(t / "ok.png")], 2,
     "is the input file itself; write the annotated output to another file"),
    ("out-folder-missing", lambda t: ["--image", IMG(t), "--out", str(t / "no" / "o.png")], 2,
     "does not exist; create it first"),
    ("out-is-a-folder", lambda t: ["--image", IMG(t), "--out", str(t)], 2, "is a folder; give a file name"),
    ("out-image-as-video", lambda t: ["--image", IMG(t), "--out", str(t / "o.avi")], 2,
     "an --image run writes an image"),
    ("out-video-as-image", lambda t: ["--video", _video(t / "v.avi", (320, 240)), "--out", str(t / "o.png")], 2,
     "a --video/--camera run writes a video"),
    ("detect-every-0", lambda t: ["--image", IMG(t), "--detect-every", "0"], 2, "--detect-every 0: give K >= 1"),
    ("max-frames-negative", lambda t: ["--image", IMG(t), "--max-frames", "-1"], 2, "--max-frames -1: give N >= 1"),
    ("threads-0", lambda t: ["--image", IMG(t), "--threads", "0"], 2, "--threads 0: give 1 to"),
    ("threads-100000", lambda t: ["--image", IMG(t), "--threads", "100000"], 2, "--threads 100000: give 1 to"),
    ("video-is-a-fifo", lambda t: ["--video", _fifo(t / "v.avi")], 2, "not a regular file (a pipe or a device)"),
    ("image-is-a-fifo", lambda t: ["--image", _fifo(t / "i.png")], 2, "not a regular file (a pipe or a device)"),
    ("model-mean-nan", lambda t: ["--model", _bundle(lambda m: m["input"].update(mean=[float("nan")]))(t),
                                  "--image", IMG(t)], 2, "mean must be finite"),
    ("model-std-inf", lambda t: ["--model", _bundle(lambda m: m["input"].update(std=[float("inf")]))(t),
                                 "--image", IMG(t)], 2, "std must be finite"),
    ("model-scale-tiny", lambda t: ["--model", _bundle(lambda m: m["input"].update(scale=1e-300))(t),
                                    "--image", IMG(t)], 2, "scale must be a finite number"),
    ("margin-minus-5", lambda t: ["--image", IMG(t), "--margin", "-5"], 2, "--margin -5.0: give a fraction"),
    ("detect-width-negative", lambda t: ["--image", IMG(t), "--detect-width", "-3"], 2, "--detect-width -3"),
    ("align-with-haar", lambda t: ["--image", IMG(t), "--align", "--detector", "haar"], 2,
     "--align needs face landmarks"),
    ("camera-negative", lambda t: ["--camera", "-1"], 2, "--camera -1: give a camera index >= 0"),
    ("threads-not-a-number", lambda t: ["--image", IMG(t), "--threads", "two"], 2, "invalid int value: 'two'"),
    ("detector-unknown", lambda t: ["--image", IMG(t), "--detector", "dlib"], 2, "invalid choice: 'dlib'"),
    ("no-source", lambda t: [], 2, "one of the arguments --image --video --camera --check is required"),
    ("model-missing", lambda t: ["--model", str(t / "nope"), "--image", IMG(t)], 2, "no such folder; give a release"),
    ("model-is-a-file", lambda t: ["--model", IMG(t), "--image", IMG(t)], 2, "is a file, not a folder"),
    ("model-no-manifest", lambda t: ["--model", str(t), "--image", IMG(t)], 2, "no manifest.json"),
    ("model-bad-json", lambda t: ["--model", _bundle(lambda m: m.clear())(t), "--image", IMG(t)], 2,
     "missing 'model'"),
    ("model-tampered", lambda t: ["--model", _tamper("model.onnx")(t), "--image", IMG(t)], 2,
     "model sha256 is"),
    ("model-file-outside", lambda t: ["--model", _bundle(lambda m: m["model"].update(file="../model.onnx"))(t),
                                      "--image", IMG(t)], 2, "must be a bare file name inside the bundle folder"),
    ("model-file-absolute", lambda t: ["--model", _bundle(lambda m: m["model"].update(file="/etc/passwd"))(t),
                                       "--image", IMG(t)], 2, "must be a bare file name"),
    ("model-wrong-types", lambda t: ["--model", _bundle(lambda m: m.update(model="model.onnx", input=[]))(t),
                                     "--image", IMG(t)], 2, "model must be a JSON object"),
    ("model-wrong-size", lambda t: ["--model", _bundle(lambda m: m["input"].update(size=[64, 64],
                                                                                  shape=[-1, 1, 64, 64]))(t),
                                    "--image", IMG(t)], 2, "input height is 48, the manifest's input.shape says 64"),
    ("model-label-count", lambda t: ["--model", _bundle(lambda m: m.update(labels=m["labels"][:5]))(t),
                                     "--image", IMG(t)], 2, "7 scores per face, the manifest has 5 labels"),
    ("model-probabilities-are-logits", lambda t: ["--model", _bundle(lambda m: m["output"].update(
        kind="probabilities"))(t), "--image", IMG(t)], 2, "set output.kind to 'logits'"),
    ("model-not-onnx", lambda t: ["--model", _bundle(model_bytes=b"\x00garbage" * 100)(t), "--image", IMG(t)], 2,
     "cannot load it as an ONNX model"),
    ("tta-unknown", lambda t: ["--model", _bundle(lambda m: m.update(tta={"mode": "rot90"}))(t), "--image", IMG(t)],
     2, "tta.mode must be one of"),
    ("detector-file-missing", lambda t: ["--model", _remove(YUNET, detector=True)(t), "--image", IMG(t)], 2,
     "detector file"),
    ("detector-tampered", lambda t: ["--model", _tamper(YUNET, detector=True)(t), "--image", IMG(t)], 2,
     "detector sha256 is"),
    ("detector-outside", lambda t: ["--model", _bundle(lambda m: m["detector"].update(file="../y.onnx"),
                                                       detector=True)(t), "--image", IMG(t)], 2,
     "detector.file is '../y.onnx'"),
    ("video-missing", lambda t: ["--video", str(t / "nope.avi")], 2, "nope.avi: no such file"),
    ("video-is-a-folder", lambda t: ["--video", str(t)], 2, "is a folder; give one video file"),
    ("video-not-a-video", lambda t: ["--video", _bytes(t / "v.avi", b"RIFF" + b"\0" * 400)], 2,
     "OpenCV cannot open it"),
    ("video-unreadable-frames", lambda t: ["--video", _video(t / "small.avi", (16, 16))], 2,
     "none of its 4 frames could be processed"),
    ("check-with-out", lambda t: ["--check", "--out", str(t / "o.png")], 2, "--check writes nothing"),
]


@pytest.mark.parametrize("build,code,fragment", [c[1:] for c in BAD_INPUTS], ids=[c[0] for c in BAD_INPUTS])
def test_bad_input_gives_one_line_and_exit_2(tmp_path, capsys, caplog, monkeypatch, build, code, fragment) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    real_imdecode = cv2.imdecode
    decoded = []
    monkeypatch.setattr(cli.cv2, "imdecode", lambda *a: decoded.append(1) or real_imdecode(*a))
    argv = build(tmp_path)
    if "--model" not in argv:
        argv = ["--model", TINY_BUNDLE] + argv
    before = {p: open(p, "rb").read() for p in argv if os.path.isfile(p)}
    try:
        rc = cli.main(argv)
    except SystemExit as e:  # argparse's own errors
        rc = e.code
    err = capsys.readouterr().err + caplog.text
    assert rc == code, err
    assert fragment in err, err
    assert "Traceback" not in err
    errors = [r for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) <= 1 and all("\n" not in r.getMessage() for r in errors)  # one line
    for p, data in before.items():  # no input was changed
        assert open(p, "rb").read() == data, p
    if "huge.png" in " ".join(argv) or "tiny.png" in " ".join(argv):
        assert not decoded  # refused from the header, before decoding


def test_missing_vendored_detector_is_a_usage_error(tmp_path, monkeypatch, caplog) -> None:
    import ferry_robot.detect as detect

    monkeypatch.setattr(detect, "MODELS_DIR", str(tmp_path))
    assert cli.main(["--model", TINY_BUNDLE, "--image", _png(tmp_path / "a.png", 100, 100)]) == 2
    assert "reinstall ferry_robot" in caplog.text and "--detector haar" in caplog.text
    caplog.clear()
    assert cli.main(["--model", TINY_BUNDLE, "--image", str(tmp_path / "a.png"), "--detector", "haar"]) == 0


def test_show_without_display_says_how(tmp_path, monkeypatch, caplog) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    assert cli.main(["--model", TINY_BUNDLE, "--image", _png(tmp_path / "a.png", 100, 100), "--show"]) == 2
    assert "--show: no display: DISPLAY is unset" in caplog.text


def test_internal_errors_are_one_line_exit_1(tmp_path, monkeypatch, caplog) -> None:
    from ferry_robot import pipeline

    def boom(self, *a, **k):
        raise RuntimeError("kaboom")

    monkeypatch.setattr(pipeline.Pipeline, "process", boom)
    assert cli.main(["--model", TINY_BUNDLE, "--image", _png(tmp_path / "a.png", 100, 100)]) == 1
    assert "internal error: RuntimeError: kaboom (re-run with -v" in caplog.text and "Traceback" not in caplog.text
