"""Face detection: YuNet and Haar on a real photograph and on composed multi-face frames (real FER2013 faces), boxes
in original-frame pixels, landmarks, the vendored file's checksum, the fallback, tracking, the crop policy and
alignment from the eye landmarks."""

from __future__ import annotations

import logging
import math
import os
import shutil

import cv2
import numpy as np
import pytest

from ferry_robot.compose import background, compose_frame
from ferry_robot.crop import CropPolicy, eye_angle
from ferry_robot.detect import (MODELS_DIR, YUNET_FILE, YUNET_SHA256, DetectConfig, DetectorError, FaceDetector,
                                HaarDetector, YuNetDetector, iou, make_detector, sha256_of)
from robot_helpers import GRACE_BOX, detectable_face, fer_faces, grace, match, need_yunet, single_face_frame

DETECTORS = ["yunet", "haar"]


def build(name: str, **kw) -> FaceDetector:
    if name == "yunet":
        need_yunet()
        return YuNetDetector(DetectConfig(**kw))
    return HaarDetector(DetectConfig(detector="haar", **kw))


# ---------------------------------------------------------------------- a real photograph
@pytest.mark.parametrize("name", DETECTORS)
def test_finds_the_face_in_a_photograph(name) -> None:
    det = build(name)
    found = det.faces(grace())
    assert len(found) == 1, found
    assert iou(found[0].box, GRACE_BOX) > 0.5, found[0].box
    assert isinstance(det, FaceDetector) and all(isinstance(v, int) for v in found[0].box)


@pytest.mark.parametrize("name", DETECTORS)
def test_boxes_are_in_original_frame_pixels(name) -> None:
    """The photograph pasted at an offset into a 1280x960 frame (detected at 320 px wide, i.e. downscaled 4x):
    the box comes back at the offset, at full-resolution size."""
    det = build(name)
    g = grace()
    ref = det.faces(g)[0].box
    frame = np.full((960, 1280, 3), 127, np.uint8)
    ox, oy = 600, 250
    frame[oy:oy + 600, ox:ox + 512] = g
    (big,) = det.faces(frame)
    shifted = (ref[0] + ox, ref[1] + oy, ref[2], ref[3])
    assert iou(big.box, shifted) > 0.7, (big.box, shifted)


def test_yunet_landmarks_lie_on_the_face() -> None:
    need_yunet()
    (d,) = YuNetDetector().faces(grace())
    x, y, w, h = d.box
    assert d.landmarks is not None and len(d.landmarks) == 5 and 0.6 < d.score <= 1.0
    (rx, ry), (lx, ly), (nx, ny), (mrx, mry), (mlx, mly) = d.landmarks
    assert x < rx < nx < lx < x + w  # right eye (image left), nose, left eye
    assert y < ry < ny < mry < y + h and y < ly < ny < mly < y + h  # eyes above the nose above the mouth
    assert abs(eye_angle(d.landmarks)) < 5  # she looks straight at the camera


@pytest.mark.parametrize("name,min_recall", [("yunet", 0.85), ("haar", 0.5)])
def test_detects_real_faces_in_composed_frames(name, min_recall) -> None:
    faces = fer_faces(per_class=12)
    rng = np.random.RandomState(7)
    det = build(name)
    n_gt = n_hit = n_fp = 0
    ious = []
    order = rng.permutation(len(faces))
    for k in range(0, 4 * 12, 4):  # 12 frames with 4 faces each
        frame, gt = compose_frame([faces[i][0] for i in order[k:k + 4]], rng)
        found = det.detect(frame)
        m = match(gt, found)
        n_gt += len(gt)
        n_hit += len(m)
        n_fp += len(found) - len(m)
        ious += [s for _, _, s in m]
    # FER2013 holds profiles, occlusions and hands: the frontal cascade finds ~65 %, YuNet ~95 % (docs/bench/robot.md)
    assert n_hit / n_gt >= min_recall, "recall {}/{}".format(n_hit, n_gt)
    assert n_fp <= 3, "{} false positives in 12 frames".format(n_fp)
    assert np.median(ious) >= 0.6  # the box frames the pasted crop


@pytest.mark.parametrize("name", DETECTORS)
def test_no_faces_in_background_frames(name) -> None:
    det = build(name)
    assert sum(len(det.detect(background(np.random.RandomState(s)))) for s in range(10)) == 0


# ---------------------------------------------------------------------- the vendored file, the fallback
def test_vendored_yunet_is_the_pinned_file() -> None:
    path = os.path.join(MODELS_DIR, YUNET_FILE)
    assert sha256_of(path) == YUNET_SHA256 and os.path.getsize(path) == 232589
    for f in ("LICENSE", "PROVENANCE.md"):
        assert os.path.isfile(os.path.join(MODELS_DIR, f)), f
    assert YUNET_SHA256 in open(os.path.join(MODELS_DIR, "PROVENANCE.md")).read()


def test_tampered_or_missing_detector_file_is_refused(tmp_path) -> None:
    need_yunet()
    bad = str(tmp_path / YUNET_FILE)
    shutil.copyfile(os.path.join(MODELS_DIR, YUNET_FILE), bad)
    data = bytearray(open(bad, "rb").read())
    data[5000] ^= 0xFF
    open(bad, "wb").write(bytes(data))
    with pytest.raises(DetectorError, match="sha256 .* expected {}".format(YUNET_SHA256)):
        YuNetDetector(DetectConfig(yunet_model=bad))
    with pytest.raises(DetectorError, match="sha256"):
        make_detector(DetectConfig(yunet_model=bad))  # no silent fallback to Haar for a changed file
    with pytest.raises(DetectorError, match="does not exist"):
        make_detector(DetectConfig(yunet_model=str(tmp_path / "nope.onnx")))


def test_falls_back_to_haar_where_opencv_has_no_yunet(monkeypatch, caplog) -> None:
    monkeypatch.delattr(cv2, "FaceDetectorYN", raising=False)
    with caplog.at_level(logging.WARNING, logger="ferry_robot.detect"):
        det = make_detector(DetectConfig())
    assert isinstance(det, HaarDetector) and det.name == "haar"
    assert "FaceDetectorYN" in caplog.text and "falling back to the Haar cascade" in caplog.text
    assert len(det.faces(grace())) == 1
    with pytest.raises(DetectorError, match="FaceDetectorYN"):
        YuNetDetector()


def test_detector_config_lists_every_problem() -> None:
    with pytest.raises(DetectorError) as e:
        DetectConfig(scale_factor=1.0, every=0, min_size=0, detector="dlib", score_threshold=1.5)
    msg = str(e.value)
    for k in ("scale_factor", "every", "min_size", "detector must be one of", "score_threshold"):
        assert k in msg, k
    with pytest.raises(DetectorError, match="available"):
        HaarDetector(DetectConfig(detector="haar", cascade="no_such_cascade.xml"))


# ---------------------------------------------------------------------- tracking between detections
def test_tracks_between_detections() -> None:
    crop = detectable_face()
    det = build("haar", every=3)
    boxes = []
    for t in range(6):  # the face moves 6 px right per frame; the cascade runs on frames 0 and 3 only
        frame, gt = single_face_frame(crop, (200 + 6 * t, 150))
        found = det(frame)
        assert len(found) == 1, "frame {}: {}".format(t, found)
        assert iou(found[0].box, gt) > 0.6, "frame {}: {} vs {}".format(t, found[0].box, gt)
        boxes.append(found[0].box)
    xs = [b[0] for b in boxes]
    assert xs[2] - xs[0] >= 8  # tracked (not frozen) between detections


def test_tracked_yunet_face_keeps_its_landmarks_moving() -> None:
    need_yunet()
    det = YuNetDetector(DetectConfig(every=4))
    g = grace()
    got = []
    for t in range(3):  # the photograph moves 8 px right per frame; YuNet runs on frame 0 only
        frame = np.full((700, 800, 3), 127, np.uint8)
        frame[50:650, 100 + 8 * t:612 + 8 * t] = g
        (d,) = det(frame)
        got.append(d)
    assert got[1].landmarks is not None and got[2].score > 0.6  # template match score
    for t in (1, 2):
        assert got[t].box[0] - got[0].box[0] == pytest.approx(8 * t, abs=3)
        assert got[t].landmarks[0][0] - got[0].landmarks[0][0] == pytest.approx(8 * t, abs=3)


def test_tracked_face_dropped_when_it_disappears() -> None:
    crop = detectable_face()
    det = build("haar", every=5)
    frame, _ = single_face_frame(crop, (200, 150))
    assert len(det(frame)) == 1
    assert det(background(np.random.RandomState(0))) == []


# ---------------------------------------------------------------------- crop policy and alignment
def test_crop_policy_geometry_and_border() -> None:
    gray = np.arange(100 * 100, dtype=np.uint32).reshape(100, 100).astype(np.uint8)
    assert CropPolicy().region((10, 20, 30, 30)) == (10, 20, 30, 30)
    assert CropPolicy(margin=0.1).region((10, 20, 30, 30)) == (7, 17, 36, 36)
    assert CropPolicy(shift_y=0.1).region((10, 20, 30, 30)) == (10, 23, 30, 30)
    assert CropPolicy().region((10, 20, 20, 30)) == (5, 20, 30, 30)  # square of the larger side
    np.testing.assert_array_equal(CropPolicy().crop(gray, (10, 20, 30, 30)), gray[20:50, 10:40])
    edge = CropPolicy(margin=0.25).crop(gray, (0, 0, 40, 40))  # leaves the frame: replicated border
    assert edge.shape == (60, 60)
    np.testing.assert_array_equal(edge[10:, 10:], gray[0:50, 0:50])
    np.testing.assert_array_equal(edge[:10, 10], np.full(10, gray[0, 0]))
    with pytest.raises(ValueError, match="margin"):
        CropPolicy(margin=2.0)


def synthetic_face(angle: float, side: int = 160):
    """A drawn face (a light disc on grey, two dark eyes, a dark mouth) rotated by ``angle`` degrees
    counter-clockwise on screen, in a 300x300 frame; returns (frame, box, landmarks) with the landmarks rotated like
    the drawing."""
    frame = np.full((300, 300), 140, np.uint8)  # background and face both lighter than the features
    c = (150.0, 150.0)
    cv2.circle(frame, (150, 150), side // 2, 200, -1)
    eyes = [(120.0, 130.0), (180.0, 130.0)]  # right eye (image left), left eye
    for ex, ey in eyes:
        cv2.circle(frame, (int(ex), int(ey)), 8, 20, -1)
    cv2.ellipse(frame, (150, 190), (28, 7), 0, 0, 360, 20, -1)
    m = cv2.getRotationMatrix2D(c, angle, 1.0)
    rot = cv2.warpAffine(frame, m, (300, 300), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    pts = [tuple(m.dot([x, y, 1.0])) for x, y in eyes + [(150.0, 160.0), (130.0, 190.0), (170.0, 190.0)]]
    box = (150 - side // 2, 150 - side // 2, side, side)
    return rot, box, pts


def dark_blobs(img: np.ndarray):
    """Centroids (x, y) of the dark blobs of a crop, largest first."""
    n, lab, st, cen = cv2.connectedComponentsWithStats((img < 100).astype(np.uint8))
    blobs = sorted(range(1, n), key=lambda i: -st[i, cv2.CC_STAT_AREA])
    return [tuple(cen[i]) for i in blobs]


@pytest.mark.parametrize("angle", [-30, -15, 15, 30])
def test_alignment_rotates_a_tilted_face_upright(angle) -> None:
    frame, box, lm = synthetic_face(angle)
    assert eye_angle(lm) == pytest.approx(-angle, abs=0.01)  # counter-clockwise on screen lifts the left eye
    tilted = CropPolicy().crop(frame, box, lm)
    upright = CropPolicy(align=True).crop(frame, box, lm)
    assert upright.shape == tilted.shape == (160, 160)

    def eyes_and_mouth(img):
        blobs = dark_blobs(img[5:-5, 5:-5])  # skip the corners (the border outside the face)
        mouth = blobs[0]  # the mouth ellipse is the largest dark blob
        eyes = sorted(blobs[1:3])
        return eyes, mouth

    (e1, e2), mouth = eyes_and_mouth(upright)
    assert abs(e1[1] - e2[1]) <= 1.0, (e1, e2)  # level eyes
    assert abs(e2[0] - e1[0] - 60) <= 2  # 60 px apart, as drawn
    assert mouth[1] > e1[1] + 50 and abs(mouth[0] - (e1[0] + e2[0]) / 2) <= 2  # mouth centred below
    (t1, t2), _ = eyes_and_mouth(tilted)
    assert abs(t1[1] - t2[1]) > 10  # the unaligned crop is still tilted


def test_alignment_leaves_upright_faces_and_haar_boxes_unchanged() -> None:
    frame, box, lm = synthetic_face(0.4)
    np.testing.assert_array_equal(CropPolicy(align=True).crop(frame, box, lm), CropPolicy().crop(frame, box, lm))
    np.testing.assert_array_equal(CropPolicy(align=True).crop(frame, box, None), CropPolicy().crop(frame, box))


def ncc(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a.astype(np.float64) - a.mean(), b.astype(np.float64) - b.mean()
    return float((a * b).sum() / math.sqrt((a * a).sum() * (b * b).sum()))


@pytest.mark.parametrize("angle", [-25, 25])
def test_alignment_of_a_rotated_photograph_with_yunet_landmarks(angle) -> None:
    """Grace Hopper rotated by +-25 degrees: YuNet's eye line sees the tilt, and the aligned 48x48 crop looks much
    more like the upright photograph's crop than the unaligned one does."""
    need_yunet()
    g = cv2.cvtColor(grace(), cv2.COLOR_BGR2GRAY)
    big = np.full((900, 900), 120, np.uint8)
    big[150:750, 194:706] = g
    m = cv2.getRotationMatrix2D((450, 450), angle, 1.0)
    rot = cv2.warpAffine(big, m, (900, 900), borderMode=cv2.BORDER_REPLICATE)
    det = YuNetDetector(DetectConfig(detect_width=0))
    (up,) = det.faces(big)
    (d,) = det.faces(rot)
    assert np.sign(eye_angle(d.landmarks)) == -np.sign(angle) and abs(eye_angle(d.landmarks)) > 10
    ref = cv2.resize(CropPolicy().crop(big, up.box), (48, 48), interpolation=cv2.INTER_AREA)
    plain = cv2.resize(CropPolicy().crop(rot, d.box), (48, 48), interpolation=cv2.INTER_AREA)
    aligned = cv2.resize(CropPolicy(align=True).crop(rot, d.box, d.landmarks), (48, 48), interpolation=cv2.INTER_AREA)
    assert ncc(aligned, ref) > ncc(plain, ref) + 0.1, (ncc(aligned, ref), ncc(plain, ref))
    assert ncc(aligned, ref) > 0.5
