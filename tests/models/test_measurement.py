"""The typed measurement records: a real profile report reads back byte for byte, a failed measurement keeps its
layout, and a malformed record is one error that names the file and every bad field."""

import json
import math
from dataclasses import replace

import pytest

from models.artifact import Artifact
from models.measurement import Measurement, MeasurementError, ProfileReport, Verdict
from profile_fixtures import RECORDED_REPORT


def _report_json() -> dict:
    return json.loads(RECORDED_REPORT.read_text())


def test_a_profile_report_reads_back_byte_for_byte():
    """profile.json of a real run (FER2013 PublicTest, flip TTA, 2 AVX2 cores): a torch teacher, an int8 ONNX with
    its paired comparisons and the whole frame, and a file that could not be measured."""
    text = RECORDED_REPORT.read_text()
    report = ProfileReport.from_dict(json.loads(text), str(RECORDED_REPORT))
    assert json.dumps(report.to_dict(), indent=2) + "\n" == text
    teacher, int8, broken = report.artifacts
    assert (teacher.kind, teacher.io, teacher.latency.pipeline, teacher.latency.face_model_only) == \
        ("torch", None, None, None)
    assert "io" not in teacher.to_dict()
    assert int8.passed and report.release_candidate.sha256 == int8.sha256
    assert int8.accuracy.n == 3589 and int8.accuracy.ci(98) == (int8.accuracy.ci98_low, int8.accuracy.ci98_high)
    assert int8.accuracy.per_class["disgust"].n == 56 and int8.latency.frame.faces == 4
    assert int8.vs_teacher.name == teacher.name and int8.vs_parent.stage == "onnx"
    assert int8.latency.pipeline.detector == "yunet" and int8.latency.host.pinned == [0, 1]
    assert broken.error and broken.latency is None and not broken.passed
    for rec in json.loads(text)["artifacts"]:
        assert json.dumps(Measurement.from_dict(rec).to_dict()) == json.dumps(rec)


def test_a_failed_measurement_keeps_its_layout(tmp_path):
    from profiles import gate
    from profiles.measure import failed_record
    from profiles.profile import load_profile

    f = tmp_path / "broken.onnx"
    f.write_bytes(b"not an onnx graph")
    art = Artifact.create(name="broken", stage="int8", path=f, config={}, preprocessing={"size": [48, 48]})
    rec = failed_record(art, "broken.onnx: cannot read the model")
    d = rec.to_dict()
    assert list(d) == ["name", "stage", "kind", "path", "sha256", "parent_sha256", "lineage", "preprocessing", "size",
                       "params", "macs", "latency", "rss_peak_mb", "error", "vs_teacher", "vs_parent", "pareto"]
    assert d["latency"] == {} and d["size"]["bytes"] == 17 and math.isnan(d["size"]["mb"])
    v = gate.gate(rec, load_profile("tiago_pp"))
    assert not v.passed and v.violations[0].check == "measurement"
    gated = replace(rec, verdict=v)
    back = Measurement.from_dict(json.loads(json.dumps(gated.to_dict())))
    assert json.dumps(back.to_dict()) == json.dumps(gated.to_dict())
    assert back.verdict.summary() == v.summary() and back.latency is None


def test_a_failed_measurement_under_another_mode_keeps_the_mode(tmp_path):
    """A run over several TTA modes writes one record per (artifact, mode): a failed flip record must read back as
    flip, not as the default "none" (two failed records of one file would otherwise look alike)."""
    from profiles.measure import failed_record

    f = tmp_path / "broken.onnx"
    f.write_bytes(b"not an onnx graph")
    art = Artifact.create(name="broken", stage="int8", path=f, config={}, preprocessing={"size": [48, 48]})
    flip = failed_record(art, "broken.onnx: cannot read the model", "flip")
    d = flip.to_dict()
    assert d["tta"] == "flip" and "labels" not in d and "measure_wall_s" not in d
    assert Measurement.from_dict(json.loads(json.dumps(d))).tta == "flip"
    assert "tta" not in failed_record(art, "broken.onnx: cannot read the model").to_dict()


def test_a_malformed_record_names_the_file_and_every_bad_field():
    d = _report_json()
    rec = d["artifacts"][1]
    rec["accuracy"]["ci98_low"] = "high"
    del rec["size"]["mb"]
    rec["latency"]["face"]["p95"] = 1.0
    rec["vs_teacher"]["n"] = 3.5
    with pytest.raises(MeasurementError) as e:
        ProfileReport.from_dict(d, "reports/profile/profile.json")
    msg = str(e.value)
    assert msg.startswith("reports/profile/profile.json: ")
    for part in ("artifacts[1].accuracy.ci98_low: expected a number, got str 'high'", "artifacts[1].size.mb: missing",
                 "artifacts[1].latency.face: unknown key(s) ['p95']",
                 "artifacts[1].vs_teacher.n: expected an integer, got float 3.5"):
        assert part in msg
    with pytest.raises(MeasurementError, match=r"record: expected an object, got list"):
        Measurement.from_dict([rec], "x.json")


def test_a_verdict_must_follow_from_its_checks_and_a_report_gates_every_record():
    d = _report_json()
    d["artifacts"][2]["verdict"]["verdict"] = "pass"  # the broken file
    with pytest.raises(MeasurementError, match=r"artifacts\[2\]\.verdict\.verdict: 'pass' does not follow"):
        ProfileReport.from_dict(d)
    d = _report_json()
    del d["artifacts"][0]["verdict"]
    with pytest.raises(MeasurementError, match=r"artifacts\[0\]\.verdict: missing"):
        ProfileReport.from_dict(d)
    d = _report_json()
    d["format"] = "ferry.profile/0"
    with pytest.raises(MeasurementError, match="format: 'ferry.profile/0'"):
        ProfileReport.from_dict(d)
    v = ProfileReport.from_dict(_report_json()).artifacts[1].verdict
    assert Verdict.from_dict(v.to_dict()) == v


def test_release_reads_the_report_through_the_schema(tmp_path):
    from export.release import ReportError, read_report

    d = _report_json()
    d["artifacts"][1]["latency"]["frame"]["faces"] = "four"
    bad = tmp_path / "profile.json"
    bad.write_text(json.dumps(d))
    with pytest.raises(ReportError, match=rf"{bad}: .*artifacts\[1\]\.latency\.frame\.faces: expected an integer"):
        read_report(bad)
    assert read_report(RECORDED_REPORT).artifacts[1].name == "fer_vgg_w48.fer2013.pruned30.int8"
