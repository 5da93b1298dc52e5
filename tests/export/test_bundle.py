"""Release bundles: written from a profile report, accepted by the robot's reader, byte-reproducible, and
self-describing — a minimal evaluator below, which imports nothing from this project (only onnxruntime, numpy, cv2
and json), recomputes the manifest's accuracy from the bundle folder and a FER2013-layout folder alone."""

import json
import math
import os
from dataclasses import replace
from pathlib import Path

import pytest

from profile_fixtures import chain, fer_dir, profiled  # noqa: F401  (pytest fixtures)


# ------------------------------------------------------------------------ the independent evaluator (no ferry code)
def independent_accuracy(bundle: Path, data: Path) -> dict:
    import cv2
    import numpy as np
    import onnxruntime as ort

    m = json.loads((bundle / "manifest.json").read_text())
    inp, out = m["input"], m["output"]
    assert inp["layout"] == "NCHW" and inp["dtype"] == "float32"
    h, w = inp["size"]
    channels = inp["shape"][1]
    interp = {"area": cv2.INTER_AREA, "linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC,
              "nearest": cv2.INTER_NEAREST}[inp["interpolation"]]
    mean = np.array(inp["mean"], np.float32).reshape(1, -1, 1, 1)
    std = np.array(inp["std"], np.float32).reshape(1, -1, 1, 1)
    sess = ort.InferenceSession(str(bundle / m["model"]["file"]), providers=["CPUExecutionProvider"])
    labels = m["labels"]
    xs, ys = [], []
    for y, label in enumerate(labels):
        for f in sorted((data / "test" / label).iterdir()):
            img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            if img.shape != (h, w):
                img = cv2.resize(img, (w, h), interpolation=interp)
            xs.append(img)
            ys.append(y)
    x = np.stack(xs).astype(np.float32)[:, None] * np.float32(inp["scale"])
    if channels == 3:
        x = np.repeat(x, 3, axis=1)
    x = (x - mean) / std
    scores = np.concatenate([sess.run([out["name"]], {inp["name"]: x[i:i + 64]})[0] for i in range(0, len(x), 64)])
    pred = scores.argmax(1)
    ys = np.array(ys)
    k, n = int((pred == ys).sum()), len(ys)
    p, z = k / n, 2.33
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return {"n": n, "correct": k, "accuracy": p, "ci98_low": centre - half, "ci98_high": centre + half}


# ------------------------------------------------------------------------ tests
@pytest.fixture(scope="module")
def bundles(profiled, tmp_path_factory):
    from export.release import release

    out = tmp_path_factory.mktemp("bundles")
    report = profiled["out"] / "profile.json"
    best = release(report, out / "best")
    int8 = release(report, out / "int8", which="fixture_student_int8")
    return {"best": best, "int8": int8, "report": report, "out": out}


@pytest.mark.slow
@pytest.mark.parametrize("which", ["best", "int8"])
def test_independent_evaluator_reproduces_manifest(bundles, fer_dir, which):
    b = bundles[which]
    m = json.loads((b / "manifest.json").read_text())
    got = independent_accuracy(b, fer_dir)
    assert got["n"] == m["metrics"]["n"] == m["metrics"]["dataset"]["n"]
    assert got["correct"] == m["metrics"]["correct"]
    assert got["accuracy"] == pytest.approx(m["metrics"]["accuracy"], abs=1e-12)
    assert got["ci98_low"] == pytest.approx(m["metrics"]["ci98_low"], abs=1e-9)
    assert got["ci98_high"] == pytest.approx(m["metrics"]["ci98_high"], abs=1e-9)


def test_manifest_is_complete(bundles, chain):
    m = json.loads((bundles["int8"] / "manifest.json").read_text())
    assert m["format"] == "ferry.release/1" and m["name"] == "fixture_student_int8"
    assert set(m["model"]) >= {"file", "sha256", "size_bytes"} and m["model"]["file"] == "model.onnx"
    assert m["model"]["sha256"] == chain["int8"].sha256  # the artifact's bytes, unchanged
    assert m["model"]["size_bytes"] == (bundles["int8"] / "model.onnx").stat().st_size
    assert set(m["input"]) >= {"name", "shape", "dtype", "layout", "color", "size", "interpolation", "scale",
                               "mean", "std"}
    assert m["input"]["shape"] == [-1, 1, 48, 48] and m["input"]["color"] == "gray"
    assert m["output"] == {"name": "logits", "kind": "logits", "shape": [-1, 7]}
    assert m["labels"] == ["angry", "disgust", "fear", "happy", "sad", "surprise", "neutral"]
    met = m["metrics"]
    for k in ("n", "accuracy", "ci95_low", "ci95_high", "ci98_low", "ci98_high", "normal_ci98_low", "macro_f1",
              "per_class_recall", "confusion", "latency_ms", "rss_peak_mb", "vs_teacher", "vs_parent"):
        assert k in met, k
    assert met["latency_ms"]["host"]["cpu"] and "isa" in met["latency_ms"]["host"]
    assert m["profile"]["name"] == "fast" and m["profile"]["verdict"] == "pass"
    assert [e["sha256"] for e in m["lineage"]] == [chain["teacher"].sha256, chain["student"].sha256,
                                                   chain["int8"].sha256]


def test_reader_accepts_and_detects_tampering(bundles, tmp_path):
    import shutil

    from ferry_robot.bundle import BundleError, load_bundle

    b = load_bundle(str(bundles["int8"]))
    assert b.labels[0] == "angry" and b.input_name == "input" and b.output_kind == "logits"
    bad = tmp_path / "bad"
    shutil.copytree(bundles["int8"], bad)
    with open(bad / "model.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(BundleError, match="sha256|size"):
        load_bundle(str(bad))


def test_bundle_is_reproducible(bundles):
    from export.release import release

    again = release(bundles["report"], bundles["out"] / "int8-again", which="fixture_student_int8")
    for f in ("model.onnx", "manifest.json"):
        assert (again / f).read_bytes() == (bundles["int8"] / f).read_bytes()
    # rewriting in place replaces atomically and leaves no temp folders behind
    release(bundles["report"], bundles["int8"], which="fixture_student_int8")
    assert sorted(os.listdir(bundles["out"])) == ["best", "int8", "int8-again"]


def test_matches_ferry_evaluate(bundles, fer_dir):
    from profiles.evaluate import evaluate

    m = json.loads((bundles["int8"] / "manifest.json").read_text())
    r = evaluate(bundles["int8"], fer_dir)
    assert (r["n"], r["correct"]) == (m["metrics"]["n"], m["metrics"]["correct"])
    assert r["per_class_recall"] == pytest.approx(m["metrics"]["per_class_recall"])


def test_release_refuses_failing_and_unknown(bundles, profiled, tmp_path):
    from export.release import ReleaseError, choose, read_report
    from models.measurement import ReleaseCandidate, Verdict

    rep = read_report(bundles["report"])
    with pytest.raises(ReleaseError, match="matches 0"):
        choose(rep, "nope")
    for rc in (None, ReleaseCandidate("forged", "0" * 64, "forged.onnx")):  # the profile's choice, never a guess
        with pytest.raises(ReleaseError, match="is not one of its passing records"):
            choose(replace(rep, release_candidate=rc))
    failed = [replace(r, verdict=Verdict(r.name, r.sha256, False)) for r in rep.artifacts]
    with pytest.raises(ReleaseError, match="no artifact passed"):
        choose(replace(rep, artifacts=failed))


def test_release_current_points_at_the_new_bundle_and_keeps_the_old(bundles, tmp_path, capsys):
    import shutil

    from export import release as R

    rel = tmp_path / "release"
    rel.mkdir()
    shutil.copytree(bundles["best"], rel / "old")
    assert R.point_current(rel / "old") == rel / "current"
    assert R.main(["--report", str(bundles["report"]), "--out", str(rel / "new"), "--current"]) == 0
    assert (rel / "current").is_symlink() and str((rel / "current").readlink()) == "new"  # relative: the repo moves
    assert (rel / "old" / "manifest.json").exists()  # kept for rollback
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["bundle"] == str(rel / "new")
    (rel / "broken").mkdir()
    with pytest.raises(Exception, match="manifest"):
        R.point_current(rel / "broken")  # a bundle the runtime cannot load never becomes current
    assert str((rel / "current").readlink()) == "new"
    folder = tmp_path / "f"
    shutil.copytree(bundles["best"], folder / "b")
    (folder / "current").mkdir()
    with pytest.raises(R.ReleaseError, match="not a symlink"):
        R.point_current(folder / "b")


# ------------------------------------------------------------------------ detector, TTA, the load check at bundle time
def _chosen(bundles, which="fixture_student_int8"):
    from export.release import choose, read_report
    from models.artifact import Artifact

    report = read_report(bundles["report"])
    chosen = choose(report, which)
    return Artifact.load(chosen.path), chosen, report


def test_bundle_names_and_carries_its_detector(bundles):
    from ferry_robot.bundle import load_bundle
    from ferry_robot.detect import YUNET_FILE, YUNET_SHA256
    from ferry_robot.pipeline import Pipeline

    b = bundles["int8"]
    m = json.loads((b / "manifest.json").read_text())
    d = m["detector"]
    assert d["name"] == "yunet" and d["file"] == YUNET_FILE and d["sha256"] == YUNET_SHA256
    assert d["size_bytes"] == (b / YUNET_FILE).stat().st_size == 232589
    assert d["input_width"] == 320 and d["score_threshold"] == 0.6 and d["nms_threshold"] == 0.3
    assert "Apache License" in (b / d["license_file"]).read_text()
    assert m["tta"] == {"mode": "none", "merge": "mean of the logits over the views"}
    rb = load_bundle(str(b))
    assert rb.files == ["model.onnx", YUNET_FILE, d["license_file"], "selftest_faces.png", "selftest_frame.png",
                        "manifest.json"]
    pipe = Pipeline.from_bundle(rb)
    assert pipe.detector.name == "yunet" and pipe.detector.path == str(b / YUNET_FILE)


def test_writer_records_the_robot_tta(bundles, tmp_path):
    from export.bundle import write_bundle
    from ferry_robot.bundle import BundleError, load_bundle
    from ferry_robot.classifier import Classifier

    art, chosen, report = _chosen(bundles)
    out = write_bundle(art, chosen, report, tmp_path / "flip", tta="flip")
    m = json.loads((out / "manifest.json").read_text())
    assert m["tta"] == {"mode": "flip", "merge": "mean of the logits over the views"}
    assert Classifier.from_bundle(load_bundle(str(out))).tta == "flip"
    with pytest.raises(BundleError, match="tta must be one of"):
        write_bundle(art, chosen, report, tmp_path / "bad", tta="mirror")
    assert not (tmp_path / "bad").exists()


def test_writer_refuses_a_model_file_that_is_not_a_bare_name(bundles, monkeypatch):
    import export.bundle as eb
    from ferry_robot.bundle import BundleError

    art, chosen, report = _chosen(bundles)
    for bad in ("../model.onnx", "weights/model.onnx", "/tmp/model.onnx"):
        monkeypatch.setattr(eb, "MODEL_FILE", bad)
        with pytest.raises(BundleError, match="bare file name"):
            eb.manifest_for(art, chosen, report, art.path)


def test_writer_refuses_a_manifest_the_model_does_not_match(bundles, tmp_path):
    """Labels that disagree with the model's outputs: the robot's classifier check fails at bundle time, so no
    bundle is written (and no temp folder is left)."""
    from export.bundle import write_bundle
    from ferry_robot.bundle import BundleError

    art, chosen, report = _chosen(bundles)
    chosen = replace(chosen, labels=chosen.labels[:6])
    with pytest.raises(BundleError, match="7 scores per face, the manifest has 6 labels"):
        write_bundle(art, chosen, report, tmp_path / "mismatch")
    assert os.listdir(tmp_path) == []


# ------------------------------------------------------------------------ the bundle proves itself (self-test)
def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def _edit(b: Path, fn) -> None:
    m = json.loads((b / "manifest.json").read_text())
    fn(m)
    (b / "manifest.json").write_text(json.dumps(m))


def _rehash(b: Path, m: dict, key_path: tuple) -> None:
    """Update the manifest entry at ``key_path`` to the file's current sha256 and size (a tamperer who also edits
    the manifest: form checks pass, only computing catches it)."""
    from ferry.io import sha256_file

    entry = m
    for k in key_path:
        entry = entry[k]
    entry["sha256"] = sha256_file(b / entry["file"])
    entry["size_bytes"] = (b / entry["file"]).stat().st_size


@pytest.mark.slow
def test_a_written_bundle_carries_a_self_test_that_passes(bundles):
    from ferry_robot.bundle import load_bundle

    m = json.loads((bundles["int8"] / "manifest.json").read_text())
    st = m["selftest"]
    assert st["faces"]["n"] == 8 and len(st["scores"]) == 8 and all(len(r) == 7 for r in st["scores"])
    assert len({max(range(7), key=r.__getitem__) for r in st["scores"]}) >= 2  # the faces give different labels
    assert isinstance(st["boxes"], list) and st["tolerance"] == 0.15
    load_bundle(str(bundles["int8"]))  # recomputes both parts


@pytest.mark.slow
@pytest.mark.parametrize("case, needle", [
    ("mean_nan", "mean must be finite"),
    ("std_inf", "std must be finite"),
    ("scale_tiny", "scale must be a finite number"),
    ("std_changed", "differ from the recorded ones"),
    ("model_swapped", "differ from the recorded ones"),
    ("model_not_onnx", "cannot load it as an ONNX model"),
    ("detector_swapped", "self-test: the detector"),
    ("scores_edited", "differ from the recorded ones"),
    ("faces_swapped", "self-test sha256"),
])
def test_the_reader_refuses_a_bundle_whose_computation_differs(bundles, tmp_path, case, needle):
    """Every case passes the form checks it could (sha256s updated); the self-test catches what it computes."""
    from ferry_robot.bundle import BundleError, load_bundle

    b = _copy(bundles["int8"], tmp_path / "b")
    if case == "mean_nan":
        _edit(b, lambda m: m["input"].__setitem__("mean", [float("nan")]))
    elif case == "std_inf":
        _edit(b, lambda m: m["input"].__setitem__("std", [float("inf")]))
    elif case == "scale_tiny":
        _edit(b, lambda m: m["input"].__setitem__("scale", 1e-300))
    elif case == "std_changed":
        _edit(b, lambda m: m["input"].__setitem__("std", [v * 3 for v in m["input"]["std"]]))
    elif case == "model_swapped":  # another valid model of the same graph: its largest weight tensor negated
        import numpy as np
        import onnx
        from onnx import numpy_helper

        g = onnx.load(str(b / "model.onnx"))
        w = max(g.graph.initializer, key=lambda t: int(np.prod(t.dims)))
        w.CopyFrom(numpy_helper.from_array(-numpy_helper.to_array(w), w.name))
        onnx.save(g, str(b / "model.onnx"))
        _edit(b, lambda m: _rehash(b, m, ("model",)))
    elif case == "model_not_onnx":
        (b / "model.onnx").write_bytes(b"not an onnx model" * 100)
        _edit(b, lambda m: _rehash(b, m, ("model",)))
    elif case == "detector_swapped":
        (b / "face_detection_yunet_2023mar.onnx").write_bytes((b / "model.onnx").read_bytes())
        _edit(b, lambda m: _rehash(b, m, ("detector",)))
    elif case == "scores_edited":
        _edit(b, lambda m: m["selftest"].__setitem__("scores", [list(reversed(r)) for r in m["selftest"]["scores"]]))
    elif case == "faces_swapped":
        (b / "selftest_faces.png").write_bytes((b / "selftest_frame.png").read_bytes())
    with pytest.raises(BundleError, match=needle):
        load_bundle(str(b))


def test_recrop_is_the_same_model_under_another_crop_policy(bundles, tmp_path, capsys):
    import hashlib
    import shutil

    from export import release as R
    from ferry_robot import selftest
    from ferry_robot.bundle import load_bundle

    rel = tmp_path / "release"
    rel.mkdir()
    shutil.copytree(bundles["int8"], rel / "old")
    before = (rel / "old" / "manifest.json").read_bytes()
    assert R.main(["--from-bundle", str(rel / "old"), "--crop-margin", "-0.05", "--out", str(rel / "new"),
                   "--current"]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["bundle"] == str(rel / "new")
    old, new = json.loads(before), json.loads((rel / "new" / "manifest.json").read_text())
    assert new["crop"] == {"margin": -0.05, "shift_y": 0.0, "chosen_on": R.CROP_CHOSEN_ON}
    assert new["derived_from"] == {"bundle": "old", "manifest_sha256": hashlib.sha256(before).hexdigest(),
                                   "created": old["created"], "changed": ["crop"], "crop_before": old.get("crop")}
    assert {k: v for k, v in new.items() if k not in ("crop", "created", "derived_from")} == \
        {k: v for k, v in old.items() if k not in ("crop", "created")}  # every measurement carried over
    assert sorted(os.listdir(rel / "new")) == sorted(os.listdir(rel / "old"))
    b = load_bundle(str(rel / "new"))
    assert b.crop_policy().margin == -0.05 and selftest.run(b) == []
    assert str((rel / "current").readlink()) == "new"
    assert R.main(["--from-bundle", str(rel / "old"), "--crop-margin", "0", "--out", str(rel / "new")]) == 2  # exists
    assert R.main(["--from-bundle", str(rel / "old"), "--out", str(rel / "x")]) == 2 and not (rel / "x").exists()
    assert (rel / "old" / "manifest.json").read_bytes() == before  # the source is kept as it was
