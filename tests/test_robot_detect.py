"""Face detection on composed multi-face frames (real FER2013 faces), tracking between detections, crop policy."""

from __future__ import annotations

import numpy as np
import pytest

from ferry_robot.compose import background, compose_frame
from ferry_robot.crop import CropPolicy
from ferry_robot.detect import DetectConfig, DetectorError, FaceDetector, iou
from robot_helpers import detectable_face, fer_faces, match, single_face_frame


def test_detects_real_faces_in_composed_frames() -> None:
    faces = fer_faces(per_class=12)
    rng = np.random.RandomState(7)
    det = FaceDetector(DetectConfig())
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
    # FER2013 holds profiles, occlusions and hands: the frontal cascade finds ~65 % (docs/bench/robot.md)
    assert n_hit / n_gt >= 0.5, "recall {}/{}".format(n_hit, n_gt)
    assert n_fp <= 3, "{} false positives in 12 frames".format(n_fp)
    assert np.median(ious) >= 0.75  # the Haar box frames a FER2013 crop closely


def test_no_faces_in_background_frames() -> None:
    det = FaceDetector(DetectConfig())
    found = sum(len(det.detect(background(np.random.RandomState(s)))) for s in range(10))
    assert found == 0


def test_tracks_between_detections() -> None:
    crop = detectable_face()
    det = FaceDetector(DetectConfig(every=3))
    boxes = []
    for t in range(6):  # the face moves 6 px right per frame; the cascade runs on frames 0 and 3 only
        frame, gt = single_face_frame(crop, (200 + 6 * t, 150))
        found = det(frame)
        assert len(found) == 1, "frame {}: {}".format(t, found)
        assert iou(found[0], gt) > 0.6, "frame {}: {} vs {}".format(t, found[0], gt)
        boxes.append(found[0])
    xs = [b[0] for b in boxes]
    assert xs[2] - xs[0] >= 8  # tracked (not frozen) between detections


def test_tracked_face_dropped_when_it_disappears() -> None:
    crop = detectable_face()
    det = FaceDetector(DetectConfig(every=5))
    frame, _ = single_face_frame(crop, (200, 150))
    assert len(det(frame)) == 1
    assert det(background(np.random.RandomState(0))) == []


def test_detector_config_lists_every_problem() -> None:
    with pytest.raises(DetectorError) as e:
        DetectConfig(scale_factor=1.0, every=0, min_size=0)
    msg = str(e.value)
    assert "scale_factor" in msg and "every" in msg and "min_size" in msg
    with pytest.raises(DetectorError, match="available"):
        FaceDetector(DetectConfig(cascade="no_such_cascade.xml"))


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
