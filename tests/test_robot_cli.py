"""The ferry-robot CLI: JSON lines, image/video output, bad frames, the default bundle."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest

from ferry_robot import LABELS
from ferry_robot import cli
from ferry_robot.compose import compose_frame
from robot_helpers import TINY_BUNDLE, detectable_face, fer_faces, match, single_face_frame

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


def test_undecodable_and_empty_images_are_skipped_with_a_warning(tmp_path, capsys, caplog) -> None:
    for name, data in (("garbage.png", b"this is not a png" * 10), ("empty.jpg", b"")):
        p = tmp_path / name
        p.write_bytes(data)
        rc = cli.main(["--model", TINY_BUNDLE, "--image", str(p), "--json"])
        assert rc == 1
        assert capsys.readouterr().out == ""
        assert "skipped frame 0" in caplog.text
        caplog.clear()
    tiny = str(tmp_path / "tiny.png")
    cv2.imwrite(tiny, np.zeros((8, 8, 3), np.uint8))  # wrong size
    assert cli.main(["--model", TINY_BUNDLE, "--image", tiny]) == 1
    assert "outside" in caplog.text


def test_missing_inputs_exit_2_with_the_fix(tmp_path, monkeypatch, caplog) -> None:
    assert cli.main(["--model", TINY_BUNDLE, "--image", str(tmp_path / "nope.png")]) == 2
    assert "no such file" in caplog.text
    monkeypatch.chdir(str(tmp_path))
    monkeypatch.setattr(cli, "_REPO", str(tmp_path))
    img = str(tmp_path / "x.png")
    cv2.imwrite(img, np.zeros((64, 64, 3), np.uint8))
    assert cli.main(["--image", img]) == 2
    assert os.path.join("models", "release", "current") in caplog.text and "--model" in caplog.text
    assert cli.main(["--model", str(tmp_path), "--image", img]) == 2
    assert "manifest.json" in caplog.text
    with pytest.raises(SystemExit):
        cli.main(["--model", TINY_BUNDLE])  # no source: argparse error
