"""Write a release bundle: a folder with ``model.onnx``, the face detector and ``manifest.json`` ("ferry.release/1").

``write_bundle(art, measured, report, out_dir, tta="none")`` copies the artifact's ONNX bytes unchanged (so the
manifest's sha256 is the artifact's) and the YuNet face detector vendored in ``ferry_robot/models/`` (checked
against its pinned sha256) with its licence, and writes a manifest that describes the model completely: the input
contract (``x = (pixel * scale - mean[c]) / std[c]`` after resizing the grayscale face crop to ``size`` with
``interpolation``; NCHW float32), the output (name, logits or probabilities, labels in output-index order, argmax),
the test-time augmentation the robot applies (``tta``: mode and merge rule), the detector (file, sha256, input
width, score and NMS thresholds), the profile's figures with n and CIs, the profile and its verdict, and the lineage
with sha256. Every file is named by a bare file name. The folder is built beside ``out_dir`` and renamed into place,
so a killed write never leaves a half bundle that looks complete; the result is read back with
:func:`ferry_robot.bundle.load_bundle` before it is kept.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

import ferry_robot
from ferry.io import sha256_file
from ferry_robot import LABELS, selftest
from ferry_robot import tta as tta_mod
from ferry_robot.bundle import FORMAT, MANIFEST, BundleError, load_bundle, validate_manifest
from ferry_robot.detect import MODELS_DIR, YUNET_FILE, YUNET_SHA256, DetectConfig
from ferry_robot.preprocess import Preprocess
from models.artifact import Artifact
from models.measurement import Measurement, ProfileReport

MODEL_FILE = "model.onnx"
DETECTOR_LICENSE = YUNET_FILE.rsplit(".", 1)[0] + ".LICENSE"
_CV2_NAMES = {"area": "INTER_AREA", "linear": "INTER_LINEAR", "cubic": "INTER_CUBIC", "nearest": "INTER_NEAREST"}
_ACC_KEYS = ("n", "correct", "accuracy", "ci95_low", "ci95_high", "ci98_low", "ci98_high", "normal_ci95_low",
             "normal_ci95_high", "normal_ci98_low", "normal_ci98_high", "macro_f1")


def _metrics(m: Measurement) -> dict[str, Any]:
    acc, face, frame = m.accuracy, m.latency.face, m.latency.frame
    out: dict[str, Any] = {k: getattr(acc, k) for k in _ACC_KEYS}
    out.update({
        "ci_method": "Wilson score (ci95: z=1.96, ci98: z=2.33); normal_*: p ± z·sqrt(p(1-p)/n)",
        "dataset": {"name": "FER2013", "split": "PublicTest (every image under test/<class>/)", "n": acc.n,
                    "layout": "test/<label>/<file>.jpg, 48x48 grayscale", "content_hash": acc.data_hash},
        "decision": "argmax over the output; label = labels[argmax]",
        "per_class_recall": {k: v.recall for k, v in acc.per_class.items()},
        "per_class": {k: v.to_dict() for k, v in acc.per_class.items()},
        "confusion": {"rows": "true label", "cols": "predicted label", "matrix": acc.confusion},
        "size_bytes": m.size.bytes, "size_mb": m.size.mb, "size_mib": m.size.mib,
        "params": m.params, "macs": m.macs,
        "latency_ms": {
            "face_batch1": {"runs": face.runs, "median_ms": face.median_ms, "p95_ms": face.p95_ms,
                            "p99_ms": face.p99_ms},
            "frame": {"faces": frame.faces, "runs": frame.runs, "median_ms": frame.median_ms, "p95_ms": frame.p95_ms,
                      "p99_ms": frame.p99_ms},
            "what": "preprocessing of one crop (or N) + session.run, after warm-up",
            "host": m.latency.host.to_dict(), "runtime": m.latency.runtime,
        },
        "rss_peak_mb": m.rss_peak_mb,
    })
    for key, pair in (("vs_teacher", m.vs_teacher), ("vs_parent", m.vs_parent)):
        if pair:
            out[key] = pair.to_dict()
    return out


def detector_block(detector_path: Path, cfg: DetectConfig = DetectConfig()) -> dict[str, Any]:
    """The manifest's ``detector`` block for the YuNet file at ``detector_path`` with ``cfg``'s settings."""
    return {"name": "yunet", "file": detector_path.name, "sha256": sha256_file(detector_path),
            "size_bytes": detector_path.stat().st_size, "license_file": DETECTOR_LICENSE,
            "input_width": cfg.width, "score_threshold": cfg.score_threshold, "nms_threshold": cfg.nms_threshold,
            "top_k": cfg.top_k, "min_size": cfg.min_size,
            "source": "OpenCV Zoo models/face_detection_yunet/face_detection_yunet_2023mar.onnx (zoo tag 4.10.0), "
                      "run with cv2.FaceDetectorYN (OpenCV >= 4.8)",
            "license": "MIT per the OpenCV Zoo model card; the zoo repository is Apache-2.0 (text in license_file)"}


def manifest_for(art: Artifact, measured: Measurement, report: ProfileReport, model_path: Path,
                 name: str | None = None, tta: str = "none", detector: dict[str, Any] | None = None
                 ) -> dict[str, Any]:
    """The manifest dict for ``art`` (already measured and gated in ``report``); validated before it is returned.

    ``tta``: the test-time augmentation the robot applies (``ferry_robot.tta.MODES``); ``detector``: the
    :func:`detector_block` of the bundle's detector file (None: no detector block)."""
    tta_mod.check_mode(tta)
    pre = Preprocess.from_dict(art.preprocessing)
    io = measured.io
    inp = pre.to_manifest(io.input)
    inp["interpolation_cv2"] = _CV2_NAMES[pre.interpolation]
    inp["recipe"] = ("gray = crop if 1 channel else cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY); "
                     "img = gray if gray.shape == (h, w) else cv2.resize(gray, (w, h), interpolation=interpolation_cv2)"
                     "; x[c] = (float32(img) * scale - mean[c]) / std[c] for each of the shape[1] channels "
                     "(gray3: the same gray image in all three); stack as N x C x h x w float32")
    prof = report.profile
    verdict = measured.verdict
    lineage = [dict(e) for e in art.lineage] + [{"name": art.name, "stage": art.stage, "sha256": art.sha256}]
    m = {
        "format": FORMAT,
        "name": name or art.name,
        "created": report.created,
        "model": {"file": MODEL_FILE, "sha256": sha256_file(model_path), "size_bytes": model_path.stat().st_size,
                  "opset": io.opset, "runtime": "onnxruntime (CPUExecutionProvider)"},
        "input": inp,
        "output": {"name": io.output, "kind": io.output_kind, "shape": [-1, len(measured.labels)]},
        "labels": list(measured.labels),
        "tta": {"mode": tta, "merge": tta_mod.MERGE},
        "metrics": _metrics(measured),
        "profile": {"name": prof["name"], "file": prof.get("file"), "sha256": prof.get("sha256"),
                    "verdict": "pass" if verdict.passed else "fail", "checks": [c.to_dict() for c in verdict.checks],
                    "warnings": list(verdict.warnings),
                    "limits": {k: prof[k] for k in ("cpu", "budget", "latency", "accuracy")}},
        "lineage": lineage,
        "runtime": {"name": "ferry-robot", "version": ferry_robot.__version__},  # the runtime it was checked with
        "source_artifact": {"name": art.name, "stage": art.stage, "sha256": art.sha256,
                            "versions": art.versions},
    }
    if detector is not None:
        m["detector"] = detector
    validate_manifest(m, "manifest for " + art.name)
    return m


def reference_inputs(report: ProfileReport, pre: Preprocess, n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """The self-test's inputs: ``n`` faces at the model's size — PublicTest faces of every class (the report's data
    set), or drawn faces when the report was measured on the embedded default — and a 320x240 frame with three of
    them pasted in, for the detector."""
    from ferry import synthetic
    from ferry.data import load
    from ferry_robot.compose import compose_frame

    data = report.data
    if data and not report.embedded_default and Path(data).exists():
        test = load(data).split("PublicTest")
        order = np.argsort(test.keys, kind="stable")
        picks = [next(i for i in order if test.labels[i] == c) for c in range(len(LABELS))]
        picks += [i for i in order if i not in picks][: n - len(picks)]
        faces = test.images[np.array(picks[:n])]
    else:
        rng = np.random.default_rng(0)
        faces = np.stack([synthetic.draw_face(i % len(LABELS), rng) for i in range(n)])
    frame, _ = compose_frame(list(faces[:3]), np.random.RandomState(0), size=(240, 320), side=(70, 100))
    return np.stack([pre.resize(f) for f in faces]), frame


def selftest_block(bundle_dir: Path, inputs: tuple[np.ndarray, np.ndarray]) -> dict[str, Any]:
    """Write the self-test files into ``bundle_dir`` and compute, with the robot's own runtime on the bundle as
    written so far, the scores and boxes they must give (``ferry_robot.selftest``)."""
    import cv2

    faces, frame = inputs
    (bundle_dir / selftest.FACES_FILE).write_bytes(selftest.faces_to_png(faces))
    ok, buf = cv2.imencode(".png", frame)
    if not ok:
        raise BundleError("cannot encode the self-test frame as PNG")
    (bundle_dir / selftest.FRAME_FILE).write_bytes(buf.tobytes())
    entry = {name: {"file": name, "sha256": sha256_file(bundle_dir / name),
                    "size_bytes": (bundle_dir / name).stat().st_size}
             for name in (selftest.FACES_FILE, selftest.FRAME_FILE)}
    b = load_bundle(str(bundle_dir))  # the manifest without its self-test yet: the model's own check runs
    return {"faces": {**entry[selftest.FACES_FILE], "n": int(len(faces))},
            "frame": entry[selftest.FRAME_FILE], **selftest.record(b, faces, frame)}


def check_loadable(bundle_dir: str) -> None:
    """Load ``bundle_dir`` as the robot does: the reader (files, sha256), the classifier checked against the
    manifest with a test call, and the detector the manifest names. Raises BundleError listing what fails."""
    from ferry_robot.classifier import Classifier, ClassifierError
    from ferry_robot.detect import DetectorError, YuNetDetector, yunet_support
    from ferry_robot.pipeline import detect_config

    b = load_bundle(bundle_dir)
    problems = []
    try:
        Classifier.from_bundle(b, threads=1)
    except ClassifierError as e:
        problems.append(str(e))
    if b.detector is not None and yunet_support() is None:
        try:
            YuNetDetector(detect_config(b))
        except DetectorError as e:
            problems.append(str(e))
    if problems:
        raise BundleError(f"{bundle_dir}: the robot could not load this bundle: {'; '.join(problems)}")


def write_bundle(art: Artifact, measured: Measurement, report: ProfileReport, out_dir: str | Path,
                 name: str | None = None, tta: str = "none", detector: DetectConfig | None = DetectConfig(),
                 crop: dict[str, Any] | None = None) -> Path:
    """Write ``out_dir/{model.onnx, <detector>.onnx, <detector>.LICENSE, manifest.json}`` atomically; returns
    ``out_dir``. ``tta``: the robot's test-time augmentation; ``detector``: the YuNet settings the manifest records
    (None: no detector in the bundle — the robot then uses its vendored copy with default settings)."""
    try:
        tta_mod.check_mode(tta)
    except tta_mod.TTAError as e:
        raise BundleError(f"{art.path}: {e}") from e
    out_dir = Path(out_dir).resolve()
    if art.path.suffix != ".onnx":
        raise BundleError(f"{art.path}: only ONNX artifacts can be released (stage {art.stage!r}); export it first")
    if measured.sha256 != art.sha256:
        raise BundleError(f"{art.path}: the report measured sha256 {measured.sha256[:12]}, the artifact is "
                          f"{art.sha256[:12]}; rerun the profile")
    if measured.size.files != [art.path.name]:
        raise BundleError(f"{art.path}: uses ONNX external data {measured.size.files[1:]}; a bundle holds one "
                          f"model.onnx — re-export without external data")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{out_dir.name}-", dir=out_dir.parent))
    try:
        shutil.copyfile(art.path, tmp / MODEL_FILE)
        if sha256_file(tmp / MODEL_FILE) != art.sha256:
            raise BundleError(f"{art.path}: copy does not match the artifact's sha256 (file changing underneath?)")
        files = [MODEL_FILE, MANIFEST]
        block = None
        if detector is not None:
            src = Path(MODELS_DIR) / YUNET_FILE
            if not src.is_file() or sha256_file(src) != YUNET_SHA256:
                raise BundleError(f"{src}: the vendored YuNet detector is missing or changed (expected sha256 "
                                  f"{YUNET_SHA256}); restore it from ../shared/models/yunet/ (PROVENANCE.md)")
            shutil.copyfile(src, tmp / YUNET_FILE)
            shutil.copyfile(Path(MODELS_DIR) / "LICENSE", tmp / DETECTOR_LICENSE)
            block = detector_block(tmp / YUNET_FILE, detector)
            if block["sha256"] != YUNET_SHA256:
                raise BundleError(f"{src}: copy does not match its sha256 (file changing underneath?)")
            files += [YUNET_FILE, DETECTOR_LICENSE]
        manifest = manifest_for(art, measured, report, tmp / MODEL_FILE, name, tta=tta, detector=block)
        if crop:  # the crop policy on detector boxes the robot applies (chosen on Training faces)
            manifest["crop"] = dict(crop)
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        manifest["selftest"] = selftest_block(tmp, reference_inputs(report, Preprocess.from_dict(art.preprocessing)))
        validate_manifest(manifest, "manifest for " + art.name)
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        files += [e["file"] for e in selftest.files(manifest["selftest"])]
        for f in files:
            with open(tmp / f, "rb") as fh:
                os.fsync(fh.fileno())
        check_loadable(str(tmp))  # the robot's own reader, classifier and detector must accept it
        os.chmod(tmp, 0o755)
        old = None
        if out_dir.exists():
            old = out_dir.with_name(f".old-{out_dir.name}-{os.getpid()}")
            os.replace(out_dir, old)
        os.replace(tmp, out_dir)
        if old is not None:
            shutil.rmtree(old)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return out_dir


def recrop(src: str | Path, out_dir: str | Path, crop: dict[str, Any]) -> Path:
    """A new bundle of ``src``'s model under another crop policy (``{"margin", "shift_y", "chosen_on"}``), written
    atomically to ``out_dir`` (a new folder: the source bundle is kept). The crop policy is what the runtime does to
    detector boxes before the model sees a face; nothing the manifest measured depends on it (accuracy and latency
    are of the model on FER2013 crops, the self-test is the classifier's scores and the detector's boxes), so every
    file is copied and every measurement carried over; the manifest gets the new ``crop`` block, a new ``created``
    and ``derived_from`` (the source bundle's name, its manifest's sha256 and date, what changed)."""
    src, out_dir = Path(src).resolve(), Path(out_dir).resolve()
    if out_dir.exists():
        raise BundleError(f"{out_dir} exists: a re-cropped bundle goes to a new folder (the previous one is kept)")
    load_bundle(str(src))  # the source must be whole: files present, sha256s as its manifest says
    raw = (src / MANIFEST).read_bytes()
    m = json.loads(raw)
    m["derived_from"] = {"bundle": src.name, "manifest_sha256": hashlib.sha256(raw).hexdigest(),
                         "created": m.get("created"), "changed": ["crop"], "crop_before": m.get("crop")}
    m["crop"] = dict(crop)
    m["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    validate_manifest(m, f"manifest for {out_dir.name}")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{out_dir.name}-", dir=out_dir.parent))
    try:
        for f in sorted(src.iterdir()):
            if f.is_file() and f.name != MANIFEST:
                shutil.copyfile(f, tmp / f.name)
        (tmp / MANIFEST).write_text(json.dumps(m, indent=2) + "\n")
        check_loadable(str(tmp))  # the robot's own reader, classifier and detector must accept it
        os.chmod(tmp, 0o755)
        os.replace(tmp, out_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return out_dir
