"""Release bundles: a folder with ``model.onnx`` and ``manifest.json`` ("ferry.release/1") that describes itself.

The manifest alone says how to turn a face crop into the model's input and its output into labels, so a program
with only onnxruntime, numpy and opencv can reproduce the reported accuracy. This module reads and validates it;
``export.bundle`` writes it. Python 3.8 compatible.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any, Dict, List

from ferry_robot.preprocess import ContractError, Preprocess

FORMAT = "ferry.release/1"
MANIFEST = "manifest.json"
_INPUT_KEYS = ("name", "shape", "dtype", "layout", "color", "size", "interpolation", "scale", "mean", "std")


class BundleError(ValueError):
    """A release bundle is invalid; the message lists every problem and the bundle's path."""


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def validate_manifest(m: Dict[str, Any], where: str = "manifest") -> None:
    """Raise BundleError listing every problem of a manifest dict (files are not checked here)."""
    problems: List[str] = []
    if not isinstance(m, dict):
        raise BundleError("{}: manifest must be a JSON object".format(where))
    if m.get("format") != FORMAT:
        problems.append("format is {!r}, expected {!r}".format(m.get("format"), FORMAT))
    for key in ("name", "model", "input", "output", "labels", "metrics", "profile", "lineage"):
        if key not in m:
            problems.append("missing {!r}".format(key))
    model = m.get("model", {})
    if isinstance(model, dict):
        for k in ("file", "sha256", "size_bytes"):
            if k not in model:
                problems.append("model.{} is missing".format(k))
    inp = m.get("input", {})
    if isinstance(inp, dict):
        for k in _INPUT_KEYS:
            if k not in inp:
                problems.append("input.{} is missing".format(k))
        if inp.get("layout", "NCHW") != "NCHW":
            problems.append("input.layout must be 'NCHW', got {!r}".format(inp.get("layout")))
        if inp.get("dtype", "float32") != "float32":
            problems.append("input.dtype must be 'float32', got {!r}".format(inp.get("dtype")))
        try:
            pre = Preprocess.from_dict({k: inp[k] for k in ("size", "color", "interpolation", "scale", "mean", "std")
                                        if k in inp})
            shape = inp.get("shape")
            if isinstance(shape, list) and len(shape) == 4 and list(shape[1:]) != [pre.channels, *pre.size]:
                problems.append("input.shape {} disagrees with color/size ({}, {})".format(shape, pre.channels,
                                                                                          pre.size))
        except (ContractError, KeyError, TypeError) as e:
            problems.append("input: {}".format(e))
    out = m.get("output", {})
    if isinstance(out, dict):
        if out.get("kind") not in ("logits", "probabilities"):
            problems.append("output.kind must be 'logits' or 'probabilities', got {!r}".format(out.get("kind")))
        if "name" not in out:
            problems.append("output.name is missing")
    labels = m.get("labels")
    if not (isinstance(labels, list) and labels and all(isinstance(x, str) for x in labels)):
        problems.append("labels must be a non-empty list of names in output-index order")
    if not isinstance(m.get("lineage", []), list):
        problems.append("lineage must be a list")
    if problems:
        raise BundleError("{}: {}".format(where, "; ".join(problems)))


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

    def __repr__(self) -> str:
        return "Bundle({!r}, name={!r})".format(self.root, self.name)


def load_bundle(root: str, verify: bool = True) -> Bundle:
    """Read ``root/manifest.json``, validate it and (``verify``) the model file's size and sha256."""
    root = os.path.abspath(os.fspath(root))
    path = os.path.join(root, MANIFEST)
    if not os.path.isfile(path):
        raise BundleError("{}: no {} — is this a ferry release bundle? (expected model.onnx + manifest.json)".format(
            root, MANIFEST))
    try:
        with open(path) as f:
            m = json.load(f)
    except ValueError as e:
        raise BundleError("{}: not valid JSON ({})".format(path, e))
    validate_manifest(m, path)
    problems = []
    model = os.path.join(root, m["model"]["file"])
    if not os.path.isfile(model):
        problems.append("model file {} is missing".format(model))
    elif verify:
        size = os.path.getsize(model)
        if size != m["model"]["size_bytes"]:
            problems.append("model size is {} bytes, manifest says {}".format(size, m["model"]["size_bytes"]))
        digest = _sha256(model)
        if digest != m["model"]["sha256"]:
            problems.append("model sha256 is {}, manifest says {}".format(digest, m["model"]["sha256"]))
    if problems:
        raise BundleError("{}: {}".format(root, "; ".join(problems)))
    return Bundle(root, m)
