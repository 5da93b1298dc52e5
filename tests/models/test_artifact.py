from __future__ import annotations

import json
from pathlib import Path

import pytest

from models.artifact import Artifact, ArtifactError, record_path_for


def _make(tmp_path: Path, name: str = "a.bin", parent: Artifact | None = None) -> Artifact:
    f = tmp_path / name
    f.write_bytes(name.encode() * 10)
    return Artifact.create(name=name, stage="onnx", path=f, config={"opset": 17}, preprocessing={"size": [48, 48]},
                           parent=parent, metrics={"size_bytes": f.stat().st_size})


def test_round_trip_and_lineage(tmp_path: Path) -> None:
    root = _make(tmp_path, "teacher.bin")
    root.save()
    child = _make(tmp_path, "child.bin", parent=root)
    rec = child.save()
    assert rec == record_path_for(tmp_path / "child.bin") and rec.name == "child.bin.artifact.json"
    back = Artifact.load(tmp_path / "child.bin")
    assert back == child
    assert back.parent_sha256 == root.sha256
    assert back.lineage == [{"name": "teacher.bin", "stage": "onnx", "sha256": root.sha256}]
    assert json.loads(rec.read_text())["path"] == "child.bin"  # relative: the folder can move
    moved = tmp_path / "moved"
    moved.mkdir()
    for p in (tmp_path / "child.bin", rec):
        p.rename(moved / p.name)
    assert Artifact.load(moved / "child.bin").path == (moved / "child.bin").resolve()


def test_changed_file_is_detected(tmp_path: Path) -> None:
    a = _make(tmp_path)
    a.save()
    (tmp_path / "a.bin").write_bytes(b"tampered")
    with pytest.raises(ArtifactError, match="sha256 of a.bin is"):
        Artifact.load(tmp_path / "a.bin")
    assert Artifact.load(tmp_path / "a.bin", verify=False).name == "a.bin"


@pytest.mark.parametrize(
    "edit,match",
    [
        (lambda d: d.pop("sha256"), r"missing keys \['sha256'\]"),
        (lambda d: d.update(colour="red"), r"unknown keys \['colour'\]"),
        (lambda d: d.update(stage="baked"), r"stage 'baked' is not one of"),
        (lambda d: d.update(sha256="xyz"), r"sha256 must be 64 lowercase hex"),
        (lambda d: d.update(format="other/9"), r"format is 'other/9'"),
        (lambda d: d.update(config=[1]), r"config must be an object"),
    ],
)
def test_validation_errors_name_the_problem(tmp_path: Path, edit, match: str) -> None:
    a = _make(tmp_path)
    rec = a.save()
    d = json.loads(rec.read_text())
    edit(d)
    rec.write_text(json.dumps(d))
    with pytest.raises(ArtifactError, match=match):
        Artifact.load(rec)


def test_all_problems_reported_at_once(tmp_path: Path) -> None:
    rec = _make(tmp_path).save()
    d = json.loads(rec.read_text())
    d.update(stage="baked", sha256="nothex")
    rec.write_text(json.dumps(d))
    with pytest.raises(ArtifactError) as e:
        Artifact.load(rec)
    assert "stage 'baked'" in str(e.value) and "sha256 must be" in str(e.value)


def test_missing_record_says_what_to_do(tmp_path: Path) -> None:
    (tmp_path / "x.onnx").write_bytes(b"1")
    with pytest.raises(ArtifactError, match="no artifact record"):
        Artifact.load(tmp_path / "x.onnx")


def test_labels_are_part_of_the_record(tmp_path: Path) -> None:
    from ferry_robot import LABELS

    root = _make(tmp_path, "teacher.bin")
    assert root.labels == list(LABELS)  # FER2013's canonical order by default
    f = tmp_path / "custom.bin"
    f.write_bytes(b"x")
    custom = Artifact.create(name="custom", stage="teacher", path=f, config={}, preprocessing={},
                             labels=["pos", "neg"])
    custom.save()
    child = _make(tmp_path, "child.bin", parent=custom)
    assert child.labels == ["pos", "neg"]  # a stage that keeps the head keeps its classes
    child.save()
    assert Artifact.load(tmp_path / "child.bin").labels == ["pos", "neg"]
    # a record written before labels existed loads with the canonical order
    rec = record_path_for(tmp_path / "child.bin")
    d = json.loads(rec.read_text())
    del d["labels"]
    rec.write_text(json.dumps(d))
    assert Artifact.load(tmp_path / "child.bin").labels == list(LABELS)
    with pytest.raises(ArtifactError, match="labels must be"):
        Artifact.create(name="bad", stage="teacher", path=f, config={}, preprocessing={}, labels=["a", "a"])


def test_a_release_bundle_is_its_source_artifact(tmp_path: Path) -> None:
    """``Artifact.from_bundle``: the committed release's model as the record it was released from — its name,
    stage, sha256 and parents from the verified manifest; a folder that is no bundle is an ArtifactError."""
    root = Path(__file__).parents[2] / "models" / "release" / "current"
    m = json.loads((root / "manifest.json").read_text())
    art = Artifact.from_bundle(root)
    assert (art.name, art.stage, art.sha256) == (m["source_artifact"]["name"], m["source_artifact"]["stage"],
                                                 m["model"]["sha256"])
    assert art.path == (root / "model.onnx").resolve() and list(art.labels) == m["labels"]
    assert art.lineage == [{k: e[k] for k in ("name", "stage", "sha256")} for e in m["lineage"][:-1]]
    assert art.parent_sha256 == m["lineage"][-2]["sha256"] and art.metrics["macs"] == m["metrics"]["macs"]
    assert art.preprocessing["size"] == m["input"]["size"]
    with pytest.raises(ArtifactError, match="not a release bundle"):
        Artifact.from_bundle(tmp_path)
