"""The fer-style Python API (EmotionRecognizer) and video analysis to CSV and a plot, through the runtime's own
pipeline; and the CLI's --csv / --plot."""

from __future__ import annotations

import csv
import os

import cv2
import numpy as np
import pytest

from ferry_robot import LABELS, cli
from ferry_robot.api import CSV_FIXED, RecognizerError, plot_emotions
from robot_helpers import GRACE, GRACE_BOX, TINY_BUNDLE, detectable_face, match, need_yunet, single_face_frame


def _video(path: str, frames: int = 6, fps: float = 10.0) -> str:
    crop = detectable_face()
    w = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), fps, (640, 480))
    for t in range(frames):
        w.write(single_face_frame(crop, (200 + 5 * t, 150))[0])
    w.release()
    return path


def test_detect_emotions_and_top_emotion_in_the_fer_habit() -> None:
    need_yunet()
    from ferry_robot import EmotionRecognizer  # the package-level name

    r = EmotionRecognizer(TINY_BUNDLE)
    img = cv2.imread(GRACE)
    faces = r.detect_emotions(img)
    assert len(faces) == 1 and set(faces[0]) == {"box", "emotions"}
    assert len(match([GRACE_BOX], [tuple(faces[0]["box"])])) == 1
    assert list(faces[0]["emotions"]) == list(LABELS)
    assert abs(sum(faces[0]["emotions"].values()) - 1) < 1e-3
    label, p = r.top_emotion(img)
    assert label == max(faces[0]["emotions"], key=faces[0]["emotions"].get) and p == faces[0]["emotions"][label]
    assert r.detect_emotions(GRACE) == faces  # a path works too, and the same image gives the same answer
    assert r.top_emotion(np.full((240, 320, 3), 127, np.uint8)) == (None, None)


def test_api_bad_input_names_it(tmp_path) -> None:
    need_yunet()
    from ferry_robot import EmotionRecognizer

    r = EmotionRecognizer(TINY_BUNDLE)
    with pytest.raises(RecognizerError, match="no such image"):
        r.detect_emotions(str(tmp_path / "missing.jpg"))
    with pytest.raises(RecognizerError, match="uint8"):
        r.detect_emotions(np.zeros((64, 64, 3), np.float32))
    with pytest.raises(RecognizerError, match="no such video"):
        r.analyze_video(str(tmp_path / "missing.mp4"))


def test_video_becomes_a_csv_row_per_face_per_frame_and_a_plot(tmp_path) -> None:
    need_yunet()
    from ferry_robot import EmotionRecognizer

    src = _video(str(tmp_path / "in.avi"))
    rows = EmotionRecognizer(TINY_BUNDLE).analyze_video(src, str(tmp_path / "out.csv"))
    with open(str(tmp_path / "out.csv")) as f:
        table = list(csv.DictReader(f))
    assert list(table[0]) == list(CSV_FIXED) + list(LABELS) + ["label"]
    assert [int(r["frame"]) for r in table] == list(range(6))  # one face in each of 6 frames
    assert [float(r["time_s"]) for r in table] == pytest.approx([i / 10.0 for i in range(6)])
    assert len({r["track_id"] for r in table}) == 1  # one tracked person
    for r in table:
        assert abs(sum(float(r[k]) for k in LABELS) - 1) < 1e-2 and r["label"] in LABELS
    img = plot_emotions(rows, LABELS, str(tmp_path / "plot.png"))
    assert cv2.imread(str(tmp_path / "plot.png")).shape == img.shape
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 7  # lines in the 7 colours, not a blank canvas


def test_cli_video_to_csv_and_plot(tmp_path) -> None:
    need_yunet()
    src = _video(str(tmp_path / "in.avi"))
    out_csv, out_png = str(tmp_path / "e.csv"), str(tmp_path / "e.png")
    assert cli.main(["--model", TINY_BUNDLE, "--video", src, "--csv", out_csv, "--plot", out_png]) == 0
    with open(out_csv) as f:
        assert len(list(csv.DictReader(f))) == 6
    assert os.path.getsize(out_png) > 1000
    assert not [n for n in os.listdir(str(tmp_path)) if n.startswith(".ferry-")]  # no temp file left


@pytest.mark.parametrize("argv,needle", [
    (["--image", GRACE, "--csv", "x.csv"], "needs --video"),
    (["--video", "VIDEO", "--csv", "x.txt"], "end the name in .csv"),
    (["--video", "VIDEO", "--plot", "x.jpg"], "end the name in .png"),
    (["--video", "VIDEO", "--csv", "nofolder/x.csv"], "does not exist"),
])
def test_cli_csv_and_plot_bad_arguments_exit_2(tmp_path, monkeypatch, caplog, argv, needle) -> None:
    monkeypatch.chdir(str(tmp_path))
    src = _video(str(tmp_path / "in.avi"), frames=1)
    assert cli.main(["--model", TINY_BUNDLE] + [src if a == "VIDEO" else a for a in argv]) == 2
    assert needle in caplog.text


def test_overlay_write_does_not_follow_a_planted_symlink(tmp_path) -> None:
    """The old fixed name X.partial could be a symlink to another file, which the write then overwrote."""
    from ferry_robot.overlay import write_image

    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    out = tmp_path / "out.png"
    os.symlink(str(victim), str(out) + ".partial")
    write_image(str(out), np.zeros((8, 8, 3), np.uint8))
    assert victim.read_text() == "keep me" and cv2.imread(str(out)).shape == (8, 8, 3)
