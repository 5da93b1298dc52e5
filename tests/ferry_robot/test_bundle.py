"""The robot's bundle reader and the classifier's load-time check: bare file names, section types, the optional
``detector`` and ``tta`` blocks, every named file's checksum, and the manifest checked against the ONNX session
(names, shapes, label count, a test call of the declared kind). Test-time augmentation computed by hand."""

from __future__ import annotations

import copy
import json
import os

import numpy as np
import pytest

from ferry_robot import LABELS, tta
from ferry_robot.bundle import BundleError, load_bundle, validate_manifest
from ferry_robot.classifier import Classifier, ClassifierError, softmax
from ferry_robot.detect import YUNET_FILE, YuNetDetector
from ferry_robot.pipeline import Pipeline, detect_config
from robot_helpers import TINY_BUNDLE, grace, make_bundle, need_yunet

with open(os.path.join(TINY_BUNDLE, "manifest.json")) as _f:
    TINY = json.load(_f)

DETECTOR = {"name": "yunet", "file": YUNET_FILE, "sha256": "8" * 64, "size_bytes": 232589, "input_width": 320,
            "score_threshold": 0.6, "nms_threshold": 0.3}


def edited(path: str, value):
    """The tiny manifest with ``path`` ("a.b") set to ``value`` (``...``: deleted)."""
    m = copy.deepcopy(TINY)
    keys = path.split(".")
    d = m
    for k in keys[:-1]:
        d = d[k]
    if value is ...:
        del d[keys[-1]]
    else:
        d[keys[-1]] = value
    return m


BAD_MANIFESTS = [
    ("model.file", "../model.onnx", "bare file name"),
    ("model.file", "/tmp/model.onnx", "bare file name"),
    ("model.file", "weights/model.onnx", "bare file name"),
    ("model.file", "weights\\model.onnx", "bare file name"),
    ("model.file", "..", "bare file name"),
    ("model.file", "", "must be a file name"),
    ("model.file", 7, "must be a file name"),
    ("model.size_bytes", "6427", "positive integer"),
    ("model", "model.onnx", "model must be a JSON object"),
    ("input", ["input"], "input must be a JSON object"),
    ("output", "logits", "output must be a JSON object"),
    ("labels", "angry", "labels must be a non-empty list"),
    ("labels", ["angry", "angry"], "duplicates"),
    ("metrics", [], "metrics must be a JSON object"),
    ("lineage", {}, "lineage must be a JSON list"),
    ("name", 3, "name must be a non-empty string"),
    ("input.shape", "[-1, 1, 48, 48]", "input.shape must be a list of 4 integers"),
    ("input.size", [64, 64], "disagrees with color/size"),
    ("output.kind", "scores", "output.kind must be"),
    ("output.shape", [-1, 6], "disagrees with the 7 labels"),
    ("tta", "flip", "tta must be an object"),
    ("tta", {"mode": "mirror"}, "tta.mode must be one of"),
    ("tta", {"mode": "flip", "merge": "max over the views"}, "merges views only by"),
    ("tta", {"mode": "flip", "views": 2}, "tta has unknown keys"),
    ("detector", dict(DETECTOR, file="../yunet.onnx"), "detector.file is '../yunet.onnx'"),
    ("detector", dict(DETECTOR, name="haar"), "detector.name must be 'yunet'"),
    ("detector", dict(DETECTOR, score_threshold=1.5), "detector.score_threshold must be a number in (0, 1)"),
    ("detector", dict(DETECTOR, input_width=-1), "detector.input_width must be an integer >= 0"),
    ("detector", dict(DETECTOR, colour="red"), "detector has unknown keys"),
    ("detector", {k: v for k, v in DETECTOR.items() if k != "sha256"}, "detector.sha256 is missing"),
]


@pytest.mark.parametrize("path,value,fragment", BAD_MANIFESTS, ids=[f"{p}={v!r}"[:40] for p, v, _ in BAD_MANIFESTS])
def test_bad_manifests_are_refused_with_the_reason(path, value, fragment) -> None:
    with pytest.raises(BundleError) as e:
        validate_manifest(edited(path, value), "m.json")
    assert fragment in str(e.value) and str(e.value).startswith("m.json: ")


def test_every_problem_is_listed_at_once() -> None:
    m = edited("model.file", "../x.onnx")
    m["labels"] = []
    m["tta"] = {"mode": "none", "x": 1}
    with pytest.raises(BundleError) as e:
        validate_manifest(m)
    msg = str(e.value)
    assert "bare file name" in msg and "labels" in msg and "unknown keys" in msg


def test_load_refuses_a_model_path_outside_the_bundle(tmp_path) -> None:
    """Even when ../model.onnx exists (the right bytes, beside the bundle), the reader does not follow it."""
    b = make_bundle(tmp_path / "b", edit=lambda m: m["model"].update(file="../model.onnx"))
    os.replace(os.path.join(b, "model.onnx"), str(tmp_path / "model.onnx"))
    with pytest.raises(BundleError, match="bare file name"):
        load_bundle(b)


def test_bundle_with_its_detector_loads_and_is_verified(tmp_path) -> None:
    need_yunet()
    b = load_bundle(make_bundle(tmp_path / "ok", detector=True))
    assert b.files == ["model.onnx", YUNET_FILE, "face_detection_yunet_2023mar.LICENSE", "manifest.json"]
    cfg = detect_config(b, every=2)
    assert cfg.yunet_model == b.detector_path and cfg.width == 320 and cfg.every == 2
    det = YuNetDetector(cfg)
    assert det.path == os.path.join(b.root, YUNET_FILE) and len(det.faces(grace())) == 1
    assert detect_config(b, "haar").detector == "haar"
    # a changed detector file is refused at load, like the model
    bad = make_bundle(tmp_path / "bad", detector=True)
    with open(os.path.join(bad, YUNET_FILE), "r+b") as f:
        f.seek(1000)
        f.write(b"\0\0\0\0")
    with pytest.raises(BundleError, match="detector sha256 is .* manifest says"):
        load_bundle(bad)
    gone = make_bundle(tmp_path / "gone", detector=True)
    os.remove(os.path.join(gone, YUNET_FILE))
    with pytest.raises(BundleError, match="detector file .* is missing"):
        load_bundle(gone)


def test_bundle_without_detector_uses_the_vendored_yunet() -> None:
    need_yunet()
    b = load_bundle(TINY_BUNDLE)
    assert b.detector is None and b.tta == "none" and b.files == ["model.onnx", "manifest.json"]
    pipe = Pipeline.from_bundle(b)
    assert pipe.detector.name == "yunet" and pipe.detector.sha256 == pipe.detector.cfg.yunet_sha256


def test_spin_modes_set_their_session_options_and_change_no_score() -> None:
    """``spin`` ("on": ONNX Runtime's default; "run": workers stop spinning when a run returns; "off": they never
    spin) is a session option only: the same faces get the same probabilities; an unknown mode is refused."""
    b = load_bundle(TINY_BUNDLE)

    def clf(spin):
        return Classifier(str(b.model_path), b.labels, b.output_kind, threads=2, preprocess=b.preprocess, spin=spin)

    def entry(c, key):  # onnxruntime raises for a key never set
        try:
            return c.session.get_session_options().get_session_config_entry(key)
        except Exception:
            return None

    on, run, off = clf("on"), clf("run"), clf("off")
    stop, allow = "session.force_spinning_stop", "session.intra_op.allow_spinning"
    assert (entry(on, stop), entry(on, allow)) == (None, None) and on.spin == "on"
    assert (entry(run, stop), entry(run, allow)) == ("1", None) and run.spin == "run"
    assert (entry(off, stop), entry(off, allow)) == (None, "0") and off.spin == "off"
    faces = np.random.default_rng(0).integers(0, 256, (5,) + tuple(b.preprocess.size), dtype=np.uint8)
    want = on.classify(faces)
    np.testing.assert_array_equal(run.classify(faces), want)
    np.testing.assert_array_equal(off.classify(faces), want)
    with pytest.raises(ClassifierError, match=r"spin must be one of \['on', 'run', 'off'\], got False"):
        clf(False)


# ---------------------------------------------------------------------- the manifest against the model
MISMATCHES = [
    (lambda m: m.update(labels=LABELS[:6], output={"name": "logits", "kind": "logits"}), "7 scores per face, the "
     "manifest has 6 labels"),
    (lambda m: m["output"].update(kind="probabilities"), "output.kind is 'probabilities' but a test call gives"),
    (lambda m: m["input"].update(size=[64, 64], shape=[-1, 1, 64, 64]), "height is 48, the manifest's input.shape "
     "says 64"),
    (lambda m: m["input"].update(name="pixels"), "input 'pixels' not in the model's inputs ['input']"),
    (lambda m: m["output"].update(name="probs"), "output 'probs' not in the model's outputs ['logits']"),
    (lambda m: m["input"].update(color="gray3", shape=[-1, 3, 48, 48], mean=[0.5] * 3, std=[0.25] * 3),
     "channels is 1, the manifest's input.shape says 3"),
]


@pytest.mark.parametrize("edit,fragment", MISMATCHES, ids=["labels", "kind", "size", "input-name", "output-name",
                                                           "channels"])
def test_manifest_is_checked_against_the_model_at_load(tmp_path, edit, fragment) -> None:
    root = make_bundle(tmp_path / "b", edit=edit)  # a valid manifest ...
    with pytest.raises(BundleError) as e:  # ... that does not describe this model: the reader itself refuses it
        load_bundle(root)
    assert fragment in str(e.value) and os.path.join(str(root), "model.onnx") in str(e.value)
    b = load_bundle(root, verify=False)  # form only: the classifier's own check says the same
    with pytest.raises(ClassifierError) as e:
        Classifier.from_bundle(b)
    assert fragment in str(e.value)


def test_a_file_that_is_not_onnx_is_reported(tmp_path) -> None:
    with pytest.raises(BundleError, match="cannot load it as an ONNX model"):
        load_bundle(make_bundle(tmp_path / "b", model_bytes=b"not an onnx model" * 50))


def _pb(field: int, payload: bytes) -> bytes:  # one length-delimited protobuf field (payload < 128 bytes)
    return bytes([field << 3 | 2, len(payload)]) + payload


def test_a_model_with_external_data_is_refused_without_the_onnx_package(tmp_path) -> None:
    """The robot has no ``onnx`` package: the reader finds external-data tensors in the wire format itself, in the
    graph's initializers and in a subgraph's tensor attribute, so weights outside model.onnx (which no sha256
    covers) never load."""
    from ferry_robot import onnxfile

    external = _pb(8, b"w") + bytes([14 << 3, 1])  # TensorProto{name: "w", data_location: EXTERNAL}
    inline = _pb(8, b"b") + _pb(9, b"\x00" * 4)  # TensorProto{name: "b", raw_data}
    graph = _pb(5, inline) + _pb(5, external)
    assert onnxfile.external_tensors(_pb(7, graph)) == ["w"]
    sub = _pb(1, _pb(5, _pb(6, _pb(5, _pb(13, _pb(1, b"location")) + _pb(8, b"deep")))))  # node.attr.g.init
    assert onnxfile.external_tensors(_pb(7, _pb(5, inline) + sub)) == ["deep"]
    with open(os.path.join(TINY_BUNDLE, TINY["model"]["file"]), "rb") as f:
        assert onnxfile.external_tensors(f.read()) == []
    path = tmp_path / "m.onnx"
    path.write_bytes(_pb(7, graph))
    with pytest.raises(ClassifierError, match=r"tensor\(s\) \['w'\] keep their data in ONNX external data files"):
        Classifier(str(path), LABELS)
    for junk in (b"", b"\xff" * 64, b"\x3a\x05abc"):
        with pytest.raises(onnxfile.NotONNX):
            onnxfile.external_tensors(junk)


def test_declared_kind_is_checked_by_a_test_call() -> None:
    """The same session: declared as probabilities its logits fail the check; declared as logits they pass."""
    b = load_bundle(TINY_BUNDLE)
    clf = Classifier.from_bundle(b)
    clf.output_kind = "probabilities"
    with pytest.raises(ClassifierError, match="probabilities"):
        clf.check(b.manifest["input"]["shape"])
    clf.output_kind = "logits"
    clf.check(b.manifest["input"]["shape"])  # the real kind: fine


# ---------------------------------------------------------------------- test-time augmentation
def faces(n: int = 3) -> np.ndarray:
    return np.random.RandomState(4).randint(0, 256, (n, 48, 48)).astype(np.uint8)


def raw_logits(clf: Classifier, pixels: np.ndarray) -> np.ndarray:
    x = clf.preprocess.normalize(pixels)
    return clf.session.run(["logits"], {"input": x})[0]


def test_flip_is_the_mean_of_the_logits_of_the_face_and_its_mirror(tmp_path) -> None:
    b = load_bundle(make_bundle(tmp_path / "b", edit=lambda m: m.update(tta={"mode": "flip", "merge": tta.MERGE})))
    assert b.tta == "flip"
    clf = Classifier.from_bundle(b)
    assert clf.tta == "flip"
    x = faces()
    by_hand = softmax((raw_logits(clf, x) + raw_logits(clf, np.ascontiguousarray(x[:, :, ::-1]))) / 2.0)
    np.testing.assert_allclose(clf.classify(x), by_hand, rtol=1e-5, atol=1e-6)
    plain = Classifier.from_bundle(b, tta="none").classify(x)
    np.testing.assert_allclose(plain, softmax(raw_logits(clf, x)), rtol=1e-5, atol=1e-6)
    assert np.abs(plain - by_hand).max() > 1e-4  # the mirror changes the answer of this untrained model


def test_tencrop_is_the_mean_over_ten_views_in_one_batch(tmp_path) -> None:
    clf = Classifier.from_bundle(load_bundle(TINY_BUNDLE), tta="tencrop")
    x = faces(2)
    views = tta.views(x, "tencrop")  # (10, 2, 48, 48)
    by_hand = softmax(np.mean([raw_logits(clf, views[v]) for v in range(10)], axis=0))
    calls = []
    real_run = clf.session.run

    def counting_run(names, feeds):
        calls.append(feeds["input"].shape)
        return real_run(names, feeds)

    clf.session.run = counting_run  # type: ignore[assignment]
    np.testing.assert_allclose(clf.classify(x), by_hand, rtol=1e-5, atol=1e-6)
    assert calls == [(20, 1, 48, 48)]  # every view of every face in one session.run


def test_pipeline_applies_the_bundle_tta(tmp_path) -> None:
    b = load_bundle(make_bundle(tmp_path / "b", edit=lambda m: m.update(tta={"mode": "flip", "merge": tta.MERGE})))
    pipe = Pipeline.from_bundle(b, smooth=False)
    crops = [np.random.RandomState(s).randint(0, 256, (90, 90)).astype(np.uint8) for s in range(2)]
    resized = np.stack([b.preprocess.resize(c) for c in crops])
    np.testing.assert_allclose(pipe.classify_crops(crops), Classifier.from_bundle(b).classify(resized), rtol=1e-6)
    with pytest.raises(ClassifierError, match="tta must be one of"):
        Classifier.from_bundle(b, tta="mirror")


def test_the_bundles_crop_policy_is_the_pipelines_and_is_validated(tmp_path) -> None:
    """A manifest's ``crop`` block (the policy chosen on Training faces) is what every pipeline built from the
    bundle crops with; the CLI's --margin overrides its margin; bad values are refused at load."""
    from ferry_robot import cli
    from ferry_robot.pipeline import Pipeline

    root = make_bundle(tmp_path / "b", edit=lambda m: m.update(crop={"margin": -0.05, "shift_y": 0.05}))
    b = load_bundle(root)
    pipe = Pipeline.from_bundle(b)
    assert (pipe.crop.margin, pipe.crop.shift_y) == (-0.05, 0.05)
    assert Pipeline.from_bundle(load_bundle(TINY_BUNDLE)).crop.margin == 0.0  # no block: the detector's box
    args = cli.build_parser().parse_args(["--model", root, "--image", "x.png", "--margin", "0.1"])
    assert cli._load(args)[1].crop.margin == 0.1 and cli._load(args)[1].crop.shift_y == 0.05
    for bad, needle in (({"margin": 5}, "margin must be in"), ({"shift": 0.1}, "unknown keys")):
        with pytest.raises(BundleError, match=needle):
            load_bundle(make_bundle(tmp_path / str(len(needle)), edit=lambda m, bad=bad: m.update(crop=bad)))
