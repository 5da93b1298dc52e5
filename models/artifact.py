"""The Artifact record: one JSON per stage output, the lineage of every release.

A record sits beside its file as ``<file>.artifact.json``. ``path`` is stored relative to the record's folder, so
a folder of artifacts can be moved as a whole. ``lineage`` is the parent chain, oldest first, each entry
``{"name", "stage", "sha256"}``; ``parent_sha256`` is the last entry's sha256 (or None for a root).
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import json
import platform
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ferry.io import sha256_file, write_json_atomic
from ferry_robot import LABELS

FORMAT = "ferry.artifact/1"
RECORD_SUFFIX = ".artifact.json"
STAGES = ("teacher", "student", "pruned", "onnx", "int8", "release", "pretrained", "teacher_logits")
DATA_STAGES = ("teacher_logits",)  # records of data a stage made from a model, not models: profiles skip them
_VERSIONED = ("torch", "timm", "torch-pruning", "onnx", "onnxruntime", "numpy", "opencv-python-headless")


class ArtifactError(ValueError):
    """An artifact record is invalid; the message lists every problem and the record's path."""


def library_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in _VERSIONED:
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


@dataclass(frozen=True)
class Artifact:
    name: str
    stage: str
    path: Path  # absolute once loaded; stored relative to the record
    sha256: str
    parent_sha256: str | None
    config: dict[str, Any]
    preprocessing: dict[str, Any]
    metrics: dict[str, Any] = field(default_factory=dict)
    versions: dict[str, str] = field(default_factory=library_versions)
    lineage: list[dict[str, str]] = field(default_factory=list)
    labels: list[str] = field(default_factory=lambda: list(LABELS))  # class names in output order
    created: str = field(default_factory=lambda: _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
    format: str = FORMAT

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(
        cls,
        *,
        name: str,
        stage: str,
        path: str | Path,
        config: dict[str, Any],
        preprocessing: dict[str, Any],
        parent: "Artifact | None" = None,
        metrics: dict[str, Any] | None = None,
        labels: list[str] | None = None,
    ) -> "Artifact":
        """Record for a file that exists now; hashes it and extends the parent's lineage. ``labels`` default to
        the parent's (a stage that does not change the head keeps its classes), else FER2013's canonical order."""
        path = Path(path).resolve()
        lineage = []
        if parent is not None:
            lineage = list(parent.lineage) + [{"name": parent.name, "stage": parent.stage, "sha256": parent.sha256}]
        art = cls(
            name=name,
            stage=stage,
            path=path,
            sha256=sha256_file(path),
            parent_sha256=parent.sha256 if parent else None,
            config=dict(config),
            preprocessing=dict(preprocessing),
            metrics=dict(metrics or {}),
            lineage=lineage,
            labels=list(labels if labels is not None else (parent.labels if parent is not None else LABELS)),
        )
        art._check()
        return art

    @classmethod
    def from_bundle(cls, folder: str | Path) -> "Artifact":
        """The record of a release bundle's model, rebuilt from its manifest after ``ferry_robot.bundle`` verified
        the bundle (files, sha256, self-test): the source artifact's name, stage, labels, preprocessing, counts and
        lineage; ``path`` is the bundle's model file. The manifest's lineage ends with the source itself, which the
        record's lineage (parents only) leaves out when the bundle holds the source byte for byte. ArtifactError
        names the folder when it is no bundle or does not verify."""
        from ferry_robot.bundle import BundleError, load_bundle

        try:
            b = load_bundle(str(folder))
        except BundleError as e:
            raise ArtifactError(f"{folder}: not a release bundle that verifies ({e})") from e
        src, metrics = b.manifest["source_artifact"], b.manifest["metrics"]
        sha = sha256_file(b.model_path)
        chain = [{k: e[k] for k in ("name", "stage", "sha256")} for e in b.manifest["lineage"]]
        if chain and chain[-1]["sha256"] == sha:
            chain = chain[:-1]
        art = cls(name=src["name"], stage=src["stage"], path=Path(b.model_path).resolve(), sha256=sha,
                  parent_sha256=chain[-1]["sha256"] if chain else None, config={"bundle": b.name},
                  preprocessing=b.preprocess.to_dict(), lineage=chain, labels=list(b.labels),
                  metrics={k: metrics[k] for k in ("params", "macs") if k in metrics})
        art._check(Path(folder))
        return art

    # ------------------------------------------------------------------ IO
    @property
    def record_path(self) -> Path:
        return record_path_for(self.path)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["path"] = self.path.name
        return d

    def save(self) -> Path:
        """Write the record atomically beside the artifact; returns the record's path."""
        self._check()
        write_json_atomic(self.record_path, self.to_json())
        return self.record_path

    @classmethod
    def load(cls, path: str | Path, verify: bool = True) -> "Artifact":
        """Load a record from the artifact file or its ``.artifact.json``; ``verify`` checks the file's sha256."""
        path = Path(path)
        rec = path if path.name.endswith(RECORD_SUFFIX) else record_path_for(path)
        if not rec.exists():
            raise ArtifactError(f"{rec}: no artifact record; was {path} written by a ferry stage?")
        try:
            d = json.loads(rec.read_text())
        except json.JSONDecodeError as e:
            raise ArtifactError(f"{rec}: not valid JSON ({e})") from e
        problems = []
        if not isinstance(d, dict):
            raise ArtifactError(f"{rec}: a record must be a JSON object")
        fields = {f for f in cls.__dataclass_fields__}
        required = fields - {"metrics", "versions", "lineage", "created", "labels"}  # labels: absent in the first reference records (w16, w32, w48 of 2026-12-12), which mean LABELS
        missing = sorted(required - set(d))
        unknown = sorted(set(d) - fields)
        if missing:
            problems.append(f"missing keys {missing}")
        if unknown:
            problems.append(f"unknown keys {unknown}")
        if problems:
            raise ArtifactError(f"{rec}: " + "; ".join(problems))
        d["path"] = (rec.parent / d["path"]).resolve()
        art = cls(**d)
        art._check(rec, verify=verify)
        return art

    def _check(self, rec: Path | None = None, verify: bool = False) -> None:
        where = rec or self.record_path
        problems = []
        if self.format != FORMAT:
            problems.append(f"format is {self.format!r}, expected {FORMAT!r}")
        if self.stage not in STAGES:
            problems.append(f"stage {self.stage!r} is not one of {list(STAGES)}")
        if not isinstance(self.name, str) or not self.name:
            problems.append("name must be a non-empty string")
        for key in ("sha256",):
            v = getattr(self, key)
            if not (isinstance(v, str) and len(v) == 64 and all(c in "0123456789abcdef" for c in v)):
                problems.append(f"{key} must be 64 lowercase hex digits, got {v!r}")
        if self.parent_sha256 is not None and (not isinstance(self.parent_sha256, str) or len(self.parent_sha256) != 64):
            problems.append(f"parent_sha256 must be null or 64 hex digits, got {self.parent_sha256!r}")
        if self.lineage and self.lineage[-1].get("sha256") != self.parent_sha256:
            problems.append("lineage's last entry does not match parent_sha256")
        for key in ("config", "preprocessing", "metrics", "versions"):
            if not isinstance(getattr(self, key), dict):
                problems.append(f"{key} must be an object")
        if not (isinstance(self.labels, list) and self.labels and all(isinstance(x, str) and x for x in self.labels)
                and len(set(self.labels)) == len(self.labels)):
            problems.append(f"labels must be a non-empty list of distinct class names, got {self.labels!r}")
        if verify:
            if not self.path.exists():
                problems.append(f"artifact file {self.path} is missing")
            else:
                actual = sha256_file(self.path)
                if actual != self.sha256:
                    problems.append(f"sha256 of {self.path.name} is {actual}, record says {self.sha256} (file changed?)")
        if problems:
            raise ArtifactError(f"{where}: " + "; ".join(problems))


def record_path_for(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + RECORD_SUFFIX)
