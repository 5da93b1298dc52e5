"""Preprocessing parity (runtime vs the contract vs training) and the ONNX classifier."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from ferry_robot import LABELS
from ferry_robot.bundle import BundleError, load_bundle
from ferry_robot.classifier import Classifier, ClassifierError, softmax
from ferry_robot.crop import CropPolicy
from ferry_robot.detect import to_gray
from ferry_robot.pipeline import Pipeline
from ferry_robot.preprocess import Preprocess
from robot_helpers import TINY_BUNDLE, detectable_face, single_face_frame


@pytest.fixture(scope="module")
def bundle():
    return load_bundle(TINY_BUNDLE)


def test_bundle_preprocess_is_the_contract(bundle) -> None:
    assert bundle.preprocess == Preprocess.from_dict(bundle.manifest["input"])
    assert bundle.preprocess == Preprocess()  # the fixture uses the default contract
    assert bundle.labels == LABELS


def test_runtime_crop_gives_identical_tensor(bundle) -> None:
    crop = detectable_face()
    frame, box = single_face_frame(crop, (300, 120), side=144)
    pipe = Pipeline.from_bundle(bundle, smooth=False)
    runtime_crop = CropPolicy().crop(to_gray(frame), box)
    # the pasted region comes back byte for byte, and the runtime's tensor is the contract's tensor
    np.testing.assert_array_equal(runtime_crop, frame[120:264, 300:444, 0])
    expected = Preprocess.from_dict(bundle.manifest["input"])([frame[120:264, 300:444, 0]])
    got = pipe.preprocess([runtime_crop])
    assert got.dtype == np.float32 and got.shape == (1, 1, 48, 48)
    assert np.array_equal(got, expected)
    # and the classifier sees exactly that tensor: same probabilities as classifying the tensor directly
    np.testing.assert_array_equal(pipe.classify_crops([runtime_crop]), pipe.classifier(expected))


def test_training_input_is_identical() -> None:
    """optimize.trainer.to_input (the torch path used in training) == Preprocess on the same crop."""
    try:
        import torch
        from optimize.trainer import to_input
    except Exception as e:  # Python 3.8 robot session: no torch, no training code
        pytest.skip("training code not importable here ({})".format(type(e).__name__))
    rng = np.random.RandomState(0)
    crops = [rng.randint(0, 256, (48, 48)).astype(np.uint8) for _ in range(4)]
    for pre in (Preprocess(), Preprocess(size=(48, 48), color="gray3", mean=(0.485, 0.456, 0.406),
                                         std=(0.229, 0.224, 0.225))):
        runtime = pre(crops)
        pixels = torch.from_numpy(np.stack([pre.resize(c) for c in crops]).astype(np.float32))[:, None]
        train = to_input(pixels, pre).contiguous().numpy()
        assert train.shape == runtime.shape
        assert np.array_equal(train, runtime), np.abs(train - runtime).max()


def test_batch_equals_single_and_probabilities(bundle) -> None:
    clf = Classifier.from_bundle(bundle, threads=1)
    rng = np.random.RandomState(1)
    x = bundle.preprocess([rng.randint(0, 256, (70, 70)).astype(np.uint8) for _ in range(5)])
    batched = clf(x)
    single = np.concatenate([clf(x[i:i + 1]) for i in range(5)])
    np.testing.assert_allclose(batched, single, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(batched.sum(1), 1.0, atol=1e-5)
    assert clf(x[:0]).shape == (0, len(LABELS))
    with pytest.raises(ClassifierError, match="does not fit"):
        clf(np.zeros((1, 3, 48, 48), np.float32))


def test_output_kind_probabilities_is_not_softmaxed(bundle, tmp_path) -> None:
    logits_clf = Classifier.from_bundle(bundle)
    raw = logits_clf.session.run(None, {"input": np.zeros((2, 1, 48, 48), np.float32)})[0]
    np.testing.assert_allclose(logits_clf(np.zeros((2, 1, 48, 48), np.float32)), softmax(raw), rtol=1e-6)
    d = tmp_path / "b"
    shutil.copytree(TINY_BUNDLE, str(d))
    m = json.loads((d / "manifest.json").read_text())
    m["output"]["kind"] = "probabilities"
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="probabilities"):  # the reader's load-time test call sees logits
        load_bundle(str(d))
    with pytest.raises(ClassifierError, match="probabilities"):  # and so does the classifier's own check
        Classifier.from_bundle(load_bundle(str(d), verify=False))
    probs_clf = Classifier.from_bundle(load_bundle(str(d), verify=False), check=False)  # outputs passed as-is
    np.testing.assert_allclose(probs_clf(np.zeros((2, 1, 48, 48), np.float32)), raw, rtol=1e-6)


def test_bad_bundle_is_reported(tmp_path) -> None:
    d = tmp_path / "b"
    shutil.copytree(TINY_BUNDLE, str(d))
    with open(os.path.join(str(d), "model.onnx"), "ab") as f:
        f.write(b"x")
    with pytest.raises(BundleError, match="size"):
        load_bundle(str(d))
