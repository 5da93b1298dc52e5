"""Release bundles: a folder with ``model.onnx``, the face detector and ``manifest.json`` ("ferry.release/1").

The manifest alone says how to turn a face crop into the model's input and its output into labels, so a program
with only onnxruntime, numpy and opencv can reproduce the reported accuracy. This module reads and validates it;
``export.bundle`` writes it. Python 3.8 compatible.

Optional blocks (absent in older bundles):

- ``detector``: the face detector the release was checked with, a file in the bundle::

      {"name": "yunet", "file": "face_detection_yunet_2023mar.onnx", "sha256": ..., "size_bytes": ...,
       "license_file": "face_detection_yunet_2023mar.LICENSE", "input_width": 320, "score_threshold": 0.6,
       "nms_threshold": 0.3, "top_k": 50, "min_size": 48, "source": ..., "license": ...}

  ``input_width``: frames wider than this are downscaled to it (aspect kept) and YuNet's input size is set to the
  result (0: full resolution). Absent: the runtime uses the YuNet copy vendored in ``ferry_robot/models/``.
- ``tta``: ``{"mode": "none" | "flip" | "tencrop", "merge": ferry_robot.tta.MERGE}`` — test-time augmentation the
  classifier applies (absent: none).

Every file the manifest names is a bare file name inside the bundle folder (no folders, no ``..``, not absolute),
and each is checked for size and sha256 at load.
"""

from __future__ import annotations

import json
import os
from typing import Any, Dict, List, Optional, Tuple

from ferry_robot import tta as tta_mod
from ferry_robot.bundlepath import bare_name_problem
from ferry_robot.detect import sha256_of
from ferry_robot.preprocess import ContractError, Preprocess

FORMAT = "ferry.release/1"
MANIFEST = "manifest.json"
_INPUT_KEYS = ("name", "shape", "dtype", "layout", "color", "size", "interpolation", "scale", "mean", "std")
_SECTIONS = {"model": dict, "input": dict, "output": dict, "labels": list, "metrics": dict, "profile": dict,
             "lineage": list}
DETECTOR_KEYS = {"name", "file", "sha256", "size_bytes", "license_file", "input_width", "score_threshold",
                 "nms_threshold", "top_k", "min_size", "source", "license"}
_DETECTOR_REQUIRED = ("name", "file", "sha256", "size_bytes", "input_width", "score_threshold", "nms_threshold")
TTA_KEYS = {"mode", "merge"}


class BundleError(ValueError):
    """A release bundle is invalid; the message lists every problem and the bundle's path."""


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _detector_problems(d: Any) -> List[str]:
    if not isinstance(d, dict):
        return ["detector must be an object, got {}".format(type(d).__name__)]
    problems = []
    unknown = sorted(set(d) - DETECTOR_KEYS)
    if unknown:
        problems.append("detector has unknown keys {}; allowed: {}".format(unknown, sorted(DETECTOR_KEYS)))
    for k in _DETECTOR_REQUIRED:
        if k not in d:
            problems.append("detector.{} is missing".format(k))
    if "name" in d and d["name"] != "yunet":
        problems.append("detector.name must be 'yunet' (the Haar cascade ships with OpenCV and needs no block), got "
                        "{!r}".format(d["name"]))
    for k in ("file", "license_file"):
        if k in d:
            p = bare_name_problem(d[k], "detector." + k)
            if p:
                problems.append(p)
    if "sha256" in d and not (isinstance(d["sha256"], str) and len(d["sha256"]) == 64):
        problems.append("detector.sha256 must be 64 hex digits, got {!r}".format(d["sha256"]))
    for k, lo in (("size_bytes", 1), ("input_width", 0), ("top_k", 1), ("min_size", 1)):
        if k in d and not (isinstance(d[k], int) and not isinstance(d[k], bool) and d[k] >= lo):
            problems.append("detector.{} must be an integer >= {}, got {!r}".format(k, lo, d[k]))
    for k in ("score_threshold", "nms_threshold"):
        if k in d and not (_number(d[k]) and 0.0 < d[k] < 1.0):
            problems.append("detector.{} must be a number in (0, 1), got {!r}".format(k, d[k]))
    return problems


def _tta_problems(t: Any) -> List[str]:
    if not isinstance(t, dict):
        return ["tta must be an object {{\"mode\": ..., \"merge\": ...}}, got {}".format(type(t).__name__)]
    problems = []
    unknown = sorted(set(t) - TTA_KEYS)
    if unknown:
        problems.append("tta has unknown keys {}; allowed: {}".format(unknown, sorted(TTA_KEYS)))
    if t.get("mode") not in tta_mod.MODES:
        problems.append("tta.mode must be one of {}, got {!r}".format(list(tta_mod.MODES), t.get("mode")))
    if t.get("merge", tta_mod.MERGE) != tta_mod.MERGE:
        problems.append("tta.merge is {!r}; this runtime merges views only by {!r}".format(t.get("merge"),
                                                                                          tta_mod.MERGE))
    return problems


def validate_manifest(m: Dict[str, Any], where: str = "manifest") -> None:
    """Raise BundleError listing every problem of a manifest dict (files are not checked here)."""
    problems: List[str] = []
    if not isinstance(m, dict):
        raise BundleError("{}: manifest must be a JSON object, got {}".format(where, type(m).__name__))
    if m.get("format") != FORMAT:
        problems.append("format is {!r}, expected {!r}".format(m.get("format"), FORMAT))
    if "name" not in m:
        problems.append("missing 'name'")
    elif not isinstance(m["name"], str) or not m["name"]:
        problems.append("name must be a non-empty string, got {!r}".format(m["name"]))
    for key, typ in _SECTIONS.items():
        if key not in m:
            problems.append("missing {!r}".format(key))
        elif not isinstance(m[key], typ):
            problems.append("{} must be a JSON {}, got {}".format(key, "object" if typ is dict else "list",
                                                                  type(m[key]).__name__))
    model = m.get("model")
    if isinstance(model, dict):
        for k in ("file", "sha256", "size_bytes"):
            if k not in model:
                problems.append("model.{} is missing".format(k))
        if "file" in model:
            p = bare_name_problem(model["file"], "model.file")
            if p:
                problems.append(p)
        if "size_bytes" in model and not (isinstance(model["size_bytes"], int) and model["size_bytes"] > 0):
            problems.append("model.size_bytes must be a positive integer, got {!r}".format(model["size_bytes"]))
        if "sha256" in model and not isinstance(model["sha256"], str):
            problems.append("model.sha256 must be a string, got {!r}".format(model["sha256"]))
    inp = m.get("input")
    if isinstance(inp, dict):
        for k in _INPUT_KEYS:
            if k not in inp:
                problems.append("input.{} is missing".format(k))
        if inp.get("layout", "NCHW") != "NCHW":
            problems.append("input.layout must be 'NCHW', got {!r}".format(inp.get("layout")))
        if inp.get("dtype", "float32") != "float32":
            problems.append("input.dtype must be 'float32', got {!r}".format(inp.get("dtype")))
        if "name" in inp and not isinstance(inp["name"], str):
            problems.append("input.name must be a string, got {!r}".format(inp["name"]))
        try:
            pre = Preprocess.from_dict({k: inp[k] for k in ("size", "color", "interpolation", "scale", "mean", "std")
                                        if k in inp})
            shape = inp.get("shape")
            if not (isinstance(shape, list) and len(shape) == 4 and all(isinstance(s, int) for s in shape)):
                problems.append("input.shape must be a list of 4 integers [N, C, h, w], got {!r}".format(shape))
            elif list(shape[1:]) != [pre.channels, *pre.size]:
                problems.append("input.shape {} disagrees with color/size ({}, {})".format(shape, pre.channels,
                                                                                          pre.size))
        except (ContractError, KeyError, TypeError, ValueError) as e:
            problems.append("input: {}".format(e))
    out = m.get("output")
    if isinstance(out, dict):
        if out.get("kind") not in ("logits", "probabilities"):
            problems.append("output.kind must be 'logits' or 'probabilities', got {!r}".format(out.get("kind")))
        if "name" not in out:
            problems.append("output.name is missing")
        elif not isinstance(out["name"], str):
            problems.append("output.name must be a string, got {!r}".format(out["name"]))
    labels = m.get("labels")
    if not (isinstance(labels, list) and labels and all(isinstance(x, str) and x for x in labels)):
        problems.append("labels must be a non-empty list of names in output-index order")
    elif len(set(labels)) != len(labels):
        problems.append("labels {} has duplicates".format(labels))
    if isinstance(out, dict) and isinstance(labels, list) and isinstance(out.get("shape"), list):
        oshape = out["shape"]
        if len(oshape) != 2 or oshape[1] != len(labels):
            problems.append("output.shape {} disagrees with the {} labels".format(oshape, len(labels)))
    if "detector" in m:
        problems += _detector_problems(m["detector"])
    if "tta" in m:
        problems += _tta_problems(m["tta"])
    if "runtime" in m:
        problems += runtime_problems(m["runtime"])
    if "selftest" in m:
        from ferry_robot import selftest

        problems += selftest.shape_problems(m["selftest"])
    if "crop" in m:
        problems += _crop_problems(m["crop"])
    if problems:
        raise BundleError("{}: {}".format(where, "; ".join(problems)))


CROP_KEYS = {"margin", "shift_y", "chosen_on"}


def _crop_problems(c: Any) -> List[str]:
    """A manifest's ``crop`` block: the crop policy the bundle was measured with on detector boxes."""
    from ferry_robot.crop import CropPolicy

    if not isinstance(c, dict):
        return ["crop must be an object, got {}".format(type(c).__name__)]
    unknown = sorted(set(c) - CROP_KEYS)
    if unknown:
        return ["crop has unknown keys {}; allowed: {}".format(unknown, sorted(CROP_KEYS))]
    try:
        CropPolicy(margin=float(c.get("margin", 0.0)), shift_y=float(c.get("shift_y", 0.0)))
    except (TypeError, ValueError) as e:
        return ["crop: {}".format(e)]
    return []


def _version(v: str) -> Tuple[int, ...]:
    return tuple(int(x) for x in v.split("."))


def runtime_problems(r: Any) -> List[str]:
    """A manifest's ``runtime`` block: ``{"name": "ferry-robot", "version": V}``, the runtime the bundle was
    checked with; this runtime must be at least that version (an older robot runtime is told to upgrade)."""
    from ferry_robot import __version__

    if not isinstance(r, dict) or not isinstance(r.get("version"), str):
        return ["runtime must be an object with a version string, got {!r}".format(r)]
    try:
        need = _version(r["version"])
    except ValueError:
        return ["runtime.version {!r} is not a dotted version".format(r["version"])]
    if _version(__version__) < need:
        return ["this bundle was checked with ferry-robot {}, and this runtime is {} (older): upgrade the robot's "
                "runtime (nox -s ship -- --to DEST --runtime dist/ferry_robot-{}-py3-none-any.whl)".format(
                    r["version"], __version__, r["version"])]
    return []


class Bundle(object):
    """A validated release bundle on disk."""

    def __init__(self, root: str, manifest: Dict[str, Any]):
        self.root = root
        self.manifest = manifest
        self.name = manifest["name"]  # type: str
        self.labels = tuple(manifest["labels"])
        self.model_path = os.path.join(root, manifest["model"]["file"])
        self.input_name = manifest["input"]["name"]  # type: str
        self.output_name = manifest["output"]["name"]  # type: str
        self.output_kind = manifest["output"]["kind"]  # type: str
        inp = manifest["input"]
        self.preprocess = Preprocess.from_dict({k: inp[k] for k in ("size", "color", "interpolation", "scale",
                                                                    "mean", "std")})
        self.detector = manifest.get("detector")  # type: Optional[Dict[str, Any]]
        self.detector_path = (os.path.join(root, self.detector["file"]) if self.detector is not None
                              else None)  # type: Optional[str]
        self.tta = manifest["tta"]["mode"] if "tta" in manifest else "none"  # type: str
        crop = manifest.get("crop") or {}
        self.crop_margin = float(crop.get("margin", 0.0))  # the crop policy it was measured with (0, 0: the box)
        self.crop_shift_y = float(crop.get("shift_y", 0.0))

    def crop_policy(self, align: bool = False, margin: Optional[float] = None) -> Any:
        """The bundle's crop policy (``margin`` overrides its margin; ``align`` as asked)."""
        from ferry_robot.crop import CropPolicy

        return CropPolicy(margin=self.crop_margin if margin is None else margin, shift_y=self.crop_shift_y,
                          align=align)

    @property
    def files(self) -> List[str]:
        """Every file of the bundle (bare names): what a ship must copy."""
        names = [self.manifest["model"]["file"]]
        if self.detector is not None:
            names.append(self.detector["file"])
            if "license_file" in self.detector:
                names.append(self.detector["license_file"])
        if "selftest" in self.manifest:
            from ferry_robot import selftest

            names += [e["file"] for e in selftest.files(self.manifest["selftest"])]
        return names + [MANIFEST]

    def __repr__(self) -> str:
        return "Bundle({!r}, name={!r})".format(self.root, self.name)


def _check_file(root: str, entry: Dict[str, Any], what: str, verify: bool) -> List[str]:
    path = os.path.join(root, entry["file"])
    if not os.path.isfile(path):
        return ["{} file {} is missing".format(what, path)]
    if not verify:
        return []
    problems = []
    size = os.path.getsize(path)
    if size != entry["size_bytes"]:
        problems.append("{} size is {} bytes, manifest says {}".format(what, size, entry["size_bytes"]))
    digest = sha256_of(path)
    if digest != entry["sha256"]:
        problems.append("{} sha256 is {}, manifest says {}".format(what, digest, entry["sha256"]))
    return problems


def load_bundle(root: str, verify: bool = True) -> Bundle:
    """Read ``root/manifest.json``, validate it and (``verify``) every named file's size and sha256, then make the
    bundle prove itself: its self-test (``ferry_robot.selftest``: reference faces -> recorded scores, reference
    frame -> recorded boxes) is recomputed; a bundle without one must at least load its model in onnxruntime and
    pass the classifier's check against the manifest."""
    root = os.path.abspath(os.fspath(root))
    path = os.path.join(root, MANIFEST)
    if not os.path.isdir(root):
        raise BundleError("{}: not a folder — pass a release bundle folder (model.onnx + manifest.json)".format(root))
    if not os.path.isfile(path):
        raise BundleError("{}: no {} — is this a ferry release bundle? (expected model.onnx + manifest.json)".format(
            root, MANIFEST))
    try:
        with open(path, "rb") as f:
            m = json.loads(f.read().decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise BundleError("{}: not valid JSON ({}); re-write the bundle (nox -s release)".format(path, e))
    except OSError as e:
        raise BundleError("{}: cannot be read ({})".format(path, e))
    validate_manifest(m, path)
    problems = _check_file(root, m["model"], "model", verify)
    if "detector" in m:
        problems += _check_file(root, m["detector"], "detector", verify)
        lic = m["detector"].get("license_file")
        if lic and not os.path.isfile(os.path.join(root, lic)):
            problems.append("detector licence file {} is missing".format(os.path.join(root, lic)))
    if "selftest" in m:
        from ferry_robot import selftest

        for entry in selftest.files(m["selftest"]):
            problems += _check_file(root, entry, "self-test", verify)
    if problems:
        raise BundleError("{}: {}".format(root, "; ".join(problems)))
    bundle = Bundle(root, m)
    if verify:
        problems = prove(bundle)
        if problems:
            raise BundleError("{}: {}".format(root, "; ".join(problems)))
    return bundle


def prove(bundle: Bundle) -> List[str]:
    """What the bundle computes, checked: its self-test, else its model's load-time check."""
    if "selftest" in bundle.manifest:
        from ferry_robot import selftest

        return selftest.run(bundle)
    from ferry_robot.classifier import Classifier, ClassifierError

    try:
        Classifier.from_bundle(bundle, threads=1)
    except ClassifierError as e:
        return [str(e)]
    return []
