"""Gate verdicts: constructed measurement records (every limit, observed value, limit, suggestion) and the fixture
chain measured end to end by profiles.run (subprocess measurements, report, plots, exit codes)."""

import json
from dataclasses import replace
from pathlib import Path

import pytest

from models.measurement import Measurement, Paired, Verdict
from profile_fixtures import RECORDED_REPORT, chain, fer_dir, profiled, write_profile  # noqa: F401  (pytest fixtures)
from profiles import gate, run
from profiles.profile import load_profile
from profiles.report import pareto

TIAGO = load_profile(Path(__file__).parents[2] / "profiles" / "tiago_pp.toml")
LABELS = ["angry", "disgust", "fear", "happy", "sad", "surprise", "neutral"]


def record(**over) -> Measurement:
    """The recorded int8 measurement with round figures that pass TIAGO; ``a__b=v`` sets the nested key a.b first."""
    per_class = {k: {"n": 56 if k == "disgust" else 500, "correct": 0, "recall": 0.6, "ci_low": 0.5, "ci_high": 0.7,
                     "ci95_low": 0.52, "ci95_high": 0.68} for k in LABELS}
    r = json.loads(RECORDED_REPORT.read_text())["artifacts"][1]
    del r["verdict"]
    r.update(name="m", sha256="ab" * 32, kind="onnx", stage="int8", rss_peak_mb=120.0, vs_teacher=None,
             vs_parent=None, size={"bytes": 2_000_000, "mb": 2.0, "mib": 1.907, "files": ["m.onnx"]})
    lat = r["latency"]
    lat["face"].update(p95_ms=3.0, median_ms=2.0, p99_ms=4.0)
    lat["frame"].update(p95_ms=9.0, faces=4)
    lat["pipeline"]["total"].update(p95_ms=20.0, median_ms=16.0)
    lat["pipeline"].update(detector="yunet", faces=4, detected_mean=4.0, faces_source="FER2013 test faces")
    lat["host"].update(cpu="AMD EPYC", isa=["avx2", "fma"], pinned=[0, 1], loadavg_1m=0.1)
    r["accuracy"].update(n=3589, accuracy=0.66, ci98_low=0.641, ci98_high=0.679, ci95_low=0.645, ci95_high=0.675,
                         per_class=per_class)
    for k, v in over.items():
        node = r
        *path, last = k.split("__")
        for p in path:
            node = node[p]
        node[last] = v
    return Measurement.from_dict(r, "test record")


def pair(diff, lo98, lo95=None, p=0.01) -> Paired:
    return Paired(name="ref", stage="teacher", sha256="cd" * 32, n=3589, a_only=100, b_only=60, diff=diff,
                  diff_ci95_low=lo95 if lo95 is not None else lo98, diff_ci95_high=0.0, diff_ci98_low=lo98,
                  diff_ci98_high=diff + (diff - lo98), mcnemar_p=p, unmatched=0, agreement=0.9)


def test_passing_record():
    v = gate.gate(record(), TIAGO, pair(-0.01, -0.02), pair(-0.002, -0.006), teacher_expected=True,
                  parent_expected=True)
    assert v.passed, v.summary()
    assert v.violations == () and v.warnings == ()
    assert {c.check.split(" ")[0] for c in v.checks} >= {"runtime", "model", "peak", "latency", "accuracy", "recall",
                                                         "paired"}


def test_every_violation_listed_with_observed_limit_and_suggestion():
    # 6/56 disgust faces: even the upper end of the 98 % CI is below the 0.25 floor (tiago_pp gates on ci_high)
    r = record(size__mb=160.0, rss_peak_mb=900.0, latency__face__p95_ms=40.0, latency__frame__p95_ms=120.0,
               latency__pipeline__total__p95_ms=41.0, accuracy__ci98_low=0.55,
               accuracy__per_class__disgust__recall=6 / 56, accuracy__per_class__disgust__ci_low=0.040,
               accuracy__per_class__disgust__ci_high=0.245)
    v = gate.gate(r, TIAGO, pair(-0.05, -0.065), pair(-0.03, -0.04), teacher_expected=True, parent_expected=True)
    assert not v.passed
    bad = {c.check.split(" (")[0]: c for c in v.violations}
    assert set(bad) == {"model file", "peak RSS", "latency per face, batch 1, p95", "latency per frame, 4 faces, p95",
                        "whole frame at 30 Hz", "accuracy 98% CI lower bound", "recall disgust 98% CI ci_high", "paired drop vs teacher",
                        "paired drop vs parent"}
    assert bad["model file"].observed == 160.0 and bad["model file"].limit == pytest.approx(148.84)
    assert bad["latency per face, batch 1, p95"].limit == 15.0
    assert bad["whole frame at 30 Hz"].limit == pytest.approx(33.333) and bad["whole frame at 30 Hz"].observed == 41.0
    assert "640x480, yunet@320 px, 4 faces" in bad["whole frame at 30 Hz"].check
    assert bad["paired drop vs teacher"].observed == pytest.approx(0.065)  # upper bound of the drop
    assert bad["paired drop vs teacher"].limit == 0.03
    assert "n=56" in bad["recall disgust 98% CI ci_high"].check
    assert all(c.suggestion for c in v.violations)
    text = v.summary()
    assert "observed 160 MB, limit 148.8 MB" in text and "quantize" in text


def test_drop_gated_on_upper_bound_not_point():
    # point drop 2 pp is inside the 3 pp margin, but the 98 % upper bound (3.5 pp) is not
    v = gate.gate(record(), TIAGO, pair(-0.02, -0.035), None, teacher_expected=True)
    assert [c.check.split(" (")[0] for c in v.violations] == ["paired drop vs teacher"]


def test_missing_inputs_fail_rather_than_pass():
    r = record(kind="torch", accuracy=None)
    v = gate.gate(r, TIAGO, None, None, teacher_expected=True)
    names = [c.check for c in v.violations]
    assert "runtime" in names and "accuracy" in names and "paired drop vs teacher" in names
    # a teacher itself (no teacher in its lineage) is not compared with one
    v = gate.gate(record(), TIAGO, None, None, teacher_expected=False)
    assert v.passed


def test_whole_frame_budget_is_checked_and_unmeasured_fails():
    r = record(latency__pipeline=None)
    v = gate.gate(r, TIAGO, None, None)
    assert [(c.check.split(" (")[0], c.observed) for c in v.violations] == [("whole frame at 30 Hz", "not measured")]
    # a detector that falls back (no cv2.FaceDetectorYN) or misses pasted faces is said, not hidden
    r = record(latency__pipeline__detector="haar", latency__pipeline__detected_mean=2.5)
    v = gate.gate(r, TIAGO, None, None)
    assert v.passed and len(v.warnings) == 2
    assert any("'yunet' is unavailable" in w for w in v.warnings) and any("2.50 of 4" in w for w in v.warnings)
    # rate_hz = 0: no frame check at all
    off = TIAGO.__class__(**{**TIAGO.__dict__, "frame": TIAGO.frame.__class__(rate_hz=0.0)})
    assert not any(c.check.startswith("whole frame") for c in gate.gate(r, off, None, None).checks)


def test_host_warnings_and_isa_limit():
    r = record(latency__host__cpu="Xeon", latency__host__isa=["avx2", "fma", "avx512f", "avx512_vnni"],
               latency__host__pinned=[0], latency__host__loadavg_1m=3.0)
    v = gate.gate(r, TIAGO, None, None)
    assert v.passed and len(v.warnings) == 3
    assert any("avx512_vnni" in w and "VNNI" in w for w in v.warnings)
    strict = TIAGO.__class__(**{**TIAGO.__dict__, "measure": TIAGO.measure.__class__(
        **{**TIAGO.measure.__dict__, "host_isa_must_match": True})})
    v = gate.gate(r, strict, None, None)
    assert not v.passed and [c.check for c in v.violations] == ["host ISA"]
    # measured competition decides over the load average (which counts the run's own threads)
    idle = record(latency__host__pinned=[0, 1], latency__host__loadavg_1m=2.1, latency__host__other_cpus=0.03)
    assert not any("load" in w or "other processes" in w for w in gate.gate(idle, TIAGO, None, None).warnings)
    busy = record(latency__host__pinned=[0, 1], latency__host__loadavg_1m=0.2, latency__host__other_cpus=0.9)
    assert any("other processes used 0.90 of the 2 pinned" in w for w in gate.gate(busy, TIAGO, None, None).warnings)


def test_ranking_and_pareto():
    def gated(ok: bool, **over) -> Measurement:
        r = record(**over)
        return replace(r, verdict=Verdict(r.name, r.sha256, ok))

    a = gated(True, name="a", sha256="a" * 64, accuracy__ci98_low=0.65)
    b = gated(True, name="b", sha256="b" * 64, accuracy__ci98_low=0.65, size__bytes=1_000_000, size__mb=1.0)
    c = gated(False, name="c", sha256="c" * 64, accuracy__ci98_low=0.70)  # best, but fails
    d = gated(True, name="d", sha256="d" * 64, accuracy__ci98_low=0.60, size__mb=0.5, latency__face__p95_ms=1.0)
    assert gate.best([a, b, c, d]).name == "b"  # ties on the lower bound: smaller file wins
    e = replace(b, name="e", sha256="e" * 64, latency=replace(b.latency, face=replace(b.latency.face, p95_ms=1.5)))
    assert gate.best([a, b, e]).name == "e"  # then faster
    assert gate.best([c]) is None
    front = {r.name for r in pareto([a, b, c, d]) if r.pareto}
    assert front == {"b", "c", "d"}  # a is dominated by b (same bound, smaller, same latency)


@pytest.mark.slow
def test_profile_run_end_to_end(profiled, chain):
    assert profiled["rc"] == 0
    rep = profiled["report"]
    names = [r["name"] for r in rep["artifacts"]]
    assert names == ["fixture_teacher", "fixture_student", "fixture_student_int8"]  # references pulled in
    by = {r["name"]: r for r in rep["artifacts"]}
    q = by["fixture_student_int8"]
    assert q["vs_teacher"]["name"] == "fixture_teacher" and q["vs_parent"]["name"] == "fixture_student"
    assert q["accuracy"]["n"] == 76 and 0 < q["accuracy"]["ci98_low"] < q["accuracy"]["accuracy"]
    assert q["latency"]["host"]["pinned"] == sorted(q["latency"]["host"]["pinned"])[:2]
    assert q["latency"]["runtime"]["intra_op_num_threads"] == 2
    assert q["latency"]["face"]["runs"] >= 40 and q["latency"]["frame"]["faces"] == 4
    assert q["latency"]["host"]["cpu"] and "isa" in q["latency"]["host"]
    assert 0 <= q["latency"]["host"]["other_cpus"] <= 2  # measured on the pinned cores, own threads excluded
    assert q["rss_peak_mb"] > q["latency"]["rss_baseline_mb"] > 10
    pl = q["latency"]["pipeline"]  # the runtime's whole frame: YuNet + 4 faces + tracking + overlay
    assert pl["faces"] == 4 and pl["total"]["runs"] == 20 and pl["size"] == [640, 480]
    assert pl["faces_source"] == "FER2013 test faces" and pl["detector"] in ("yunet", "haar")
    assert pl["total"]["median_ms"] >= pl["detect"]["median_ms"] > 0 and pl["classify"]["median_ms"] > 0
    whole = [c for c in q["verdict"]["checks"] if c["check"].startswith("whole frame at 0.2 Hz")]
    assert len(whole) == 1 and whole[0]["ok"] and whole[0]["observed"] == pytest.approx(pl["total"]["p95_ms"], abs=1e-3)
    assert by["fixture_teacher"]["params"] == 126  # from the record
    assert by["fixture_student"]["macs"] == 7 * 46 * 46 * 9 + 7 * 7  # counted from the graph
    assert rep["release_candidate"]["name"] in names
    assert all(r["verdict"]["verdict"] == "pass" for r in rep["artifacts"]), [r["verdict"]["summary"]
                                                                                  for r in rep["artifacts"]]
    out = profiled["out"]
    for f in ("profile.md", "accuracy_vs_size.png", "accuracy_vs_latency.png", "accuracy_vs_macs.png", "confusion.png"):
        assert (out / f).stat().st_size > 0
    assert (out / "accuracy_vs_size.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "profile.md").read_text()
    assert "| `fixture_student_int8` | int8 |" in md and "★" in md and "McNemar" in md
    assert "## Whole frame (640×480, 4 faces, target 0.2 Hz" in md


@pytest.mark.slow
def test_profile_run_fails_when_nothing_passes(tmp_path, chain, fer_dir, capsys):
    prof = write_profile(tmp_path / "strict.toml", floor=0.95)
    rc = run.main([str(chain["student"].path), "--profile", str(prof), "--data", str(fer_dir), "--search",
                   str(chain["teacher"].path.parent), "--out", str(tmp_path / "out"), "--no-references"])
    assert rc == 1
    rep = json.loads((tmp_path / "out" / "profile.json").read_text())
    assert rep["release_candidate"] is None
    v = rep["artifacts"][0]["verdict"]
    assert v["verdict"] == "fail" and any(c["limit"] == 0.95 for c in v["violations"])
    # its teacher was not measured (--no-references) although the lineage has one: that is a violation too
    assert any(c["check"] == "paired drop vs teacher" for c in v["violations"])


@pytest.mark.slow
def test_bad_profile_exits_2(tmp_path, chain):
    p = tmp_path / "bad.toml"
    p.write_text('name = "x"\n[cpu]\ncorez = 2\n')
    assert run.main([str(chain["student"].path), "--profile", str(p), "--out", str(tmp_path / "o")]) == 2


@pytest.mark.slow
def test_broken_artifact_fails_alone(tmp_path, chain, fer_dir):
    """A model that cannot be measured gets a failing verdict naming the error; the others are still measured."""
    from models.artifact import Artifact

    bad_path = tmp_path / "broken.onnx"
    bad_path.write_bytes(b"not an onnx graph")
    bad = Artifact.create(name="broken", stage="int8", path=bad_path, config={}, preprocessing=chain["int8"].preprocessing)
    bad.save()
    out = tmp_path / "out"
    prof = write_profile(tmp_path / "p.toml")
    rc = run.main([str(bad_path), str(chain["teacher"].path), "--profile", str(prof), "--data", str(fer_dir),
                   "--out", str(out), "--no-references"])
    rep = json.loads((out / "profile.json").read_text())
    by = {r["name"]: r for r in rep["artifacts"]}
    assert rc == 0 and by["fixture_teacher"]["verdict"]["verdict"] == "pass"
    v = by["broken"]["verdict"]
    assert v["verdict"] == "fail" and v["violations"][0]["check"] == "measurement"
    assert "broken" in (out / "profile.md").read_text()


@pytest.mark.slow
def test_the_latency_worker_runs_the_session_options_it_is_given(tmp_path, chain):
    """``measure_latency(threads=, spin=)`` reaches the worker's classifier (what bench_ort_threads compares) and
    the record says which options ran; the default is the profile's cores and the classifier's own spin mode."""
    from ferry_robot.classifier import DEFAULT_SPIN
    from profiles import measure as meas
    from profiles.profile import load_profile

    prof = load_profile(write_profile(tmp_path / "p.toml"))
    default = meas.measure_latency(chain["int8"], prof, None, tmp_path / "a")
    calm = meas.measure_latency(chain["int8"], prof, None, tmp_path / "b", threads=1, spin="off")
    assert default.latency.runtime["intra_op_num_threads"] == prof.cpu.cores
    assert default.latency.runtime["spin"] == DEFAULT_SPIN  # the runtime's own default
    assert calm.latency.runtime["intra_op_num_threads"] == 1 and calm.latency.runtime["spin"] == "off"
    assert calm.latency.host.pinned == default.latency.host.pinned  # pinned to the profile's cores either way
    assert calm.latency.face.runs >= prof.measure.min_runs


@pytest.mark.slow
def test_profile_under_flip_tta_measures_what_the_robot_runs(tmp_path, chain, fer_dir):
    """--tta flip: accuracy is the flip-averaged prediction (as models.predict computes it), the record and the
    released manifest say so, and the robot's reader gets the same mode."""
    import numpy as np

    from export import release
    from ferry.data import load_folder
    from models.predict import load_predictor, predict
    from ferry_robot.bundle import load_bundle

    prof = write_profile(tmp_path / "fast.toml")
    out = tmp_path / "out"
    rc = run.main([str(chain["student"].path), "--profile", str(prof), "--data", str(fer_dir), "--search",
                   str(chain["teacher"].path.parent), "--out", str(out), "--tta", "flip"])
    assert rc == 0
    rep = json.loads((out / "profile.json").read_text())
    assert rep["tta"] == "flip"
    rec = next(r for r in rep["artifacts"] if r["name"] == "fixture_student")
    assert rec["tta"] == "flip" and rec["accuracy"]["tta"] == "flip"
    d = load_folder(fer_dir, subdirs=("test",), progress=False)
    want = float((predict(load_predictor(chain["student"].path), d.images, "flip").argmax(1) == d.labels).mean())
    assert rec["accuracy"]["accuracy"] == want
    preds = np.load(rec["preds"])
    assert preds["y_pred"].shape == (len(d),)
    bundle = release.release(out / "profile.json", tmp_path / "bundle", which="fixture_student")
    assert load_bundle(str(bundle)).tta == "flip"


def test_several_tta_modes_are_records_the_gate_chooses_among(tmp_path, monkeypatch):
    """``--tta flip,none``: each (artifact, mode) is a record, paired with its teacher under the same mode; every
    latency is timed before any accuracy pass; the standard profile keeps the better mode (flip), the crowd
    profile's whole frame (8 faces at 30 Hz) leaves only none, and release takes the mode the report chose."""
    from types import SimpleNamespace

    import numpy as np

    from export import release
    from models.measurement import ProfileReport
    from profiles import measure as meas
    from profiles.report import markdown

    crowd = load_profile(Path(__file__).parents[2] / "profiles" / "tiago_pp_crowd.toml")
    assert crowd.frame.faces == crowd.latency.faces_per_frame == 8 and crowd.frame.rate_hz == TIAGO.frame.rate_hz
    T, S = "c" * 64, "d" * 64
    teacher = SimpleNamespace(name="t", sha256=T, lineage=[], parent_sha256=None)
    student = SimpleNamespace(name="s", sha256=S, lineage=[{"stage": "teacher", "sha256": T}], parent_sha256=None)
    views = {"none": 1, "flip": 2}  # a whole frame: 12 ms of detector and overlay + 1.4 ms per classified view
    acc = {("s", "none"): (0.68, 0.66), ("s", "flip"): (0.69, 0.67), ("t", "none"): (0.70, 0.68),
           ("t", "flip"): (0.71, 0.69)}
    y_true = np.arange(20) % 7
    # the first k faces wrong; the student agrees with its teacher under each mode, the modes differ by 2 faces:
    # paired across modes the difference would be 0.1, under the same mode it is 0 (and the drop check passes)
    wrong = {("s", "none"): 3, ("s", "flip"): 1, ("t", "none"): 3, ("t", "flip"): 1}
    calls = []

    def fake_latency(art, profile, data_dir, work, mode):
        calls.append(("latency", art.name, mode))
        r = record(name=art.name, sha256=art.sha256, tta=mode, stage="teacher" if art is teacher else "int8",
                   kind="torch" if art is teacher else "onnx",  # the teacher fails the runtime check: never chosen
                   latency__face__p95_ms=1.0 * views[mode], latency__frame__p95_ms=0.8 * views[mode] * 8,
                   latency__pipeline__total__p95_ms=12.0 + 1.4 * profile.frame.faces * views[mode])
        return replace(r, accuracy=None, preds=None)

    def fake_accuracy(rec, art, profile, data_dir, work):
        calls.append(("accuracy", art.name, rec.tta))
        point, low = acc[art.name, rec.tta]
        y_pred = y_true.copy()
        y_pred[:wrong[art.name, rec.tta]] = (y_true[:wrong[art.name, rec.tta]] + 1) % 7
        path = tmp_path / f"{art.name}-{rec.tta}.npz"
        np.savez(path, keys=np.array([f"k{i}" for i in range(20)]), y_true=y_true, y_pred=y_pred)
        a = record(accuracy__accuracy=point, accuracy__ci98_low=low).accuracy
        return replace(rec, accuracy=a, preds=str(path))

    monkeypatch.setattr(meas, "measure_interleaved", lambda jobs, profile, data_dir, work, rounds, progress:
                        [fake_latency(art, profile, data_dir, work, mode) for art, mode in jobs])
    monkeypatch.setattr(meas, "add_accuracy", fake_accuracy)
    for prof, want in ((TIAGO, "flip"), (crowd, "none")):
        calls.clear()
        rep = run.profile_artifacts([student, teacher], prof, tmp_path / "data", tmp_path / prof.name,
                                    tta="flip,none")
        assert [c[0] for c in calls] == ["latency"] * 4 + ["accuracy"] * 4  # every timing before any scoring
        assert [(r.name, r.tta) for r in rep.artifacts] == [("t", "flip"), ("t", "none"), ("s", "flip"),
                                                            ("s", "none")]
        assert rep.tta == "flip,none"
        by = {(r.name, r.tta): r for r in rep.artifacts}
        for mode in ("flip", "none"):  # paired with the teacher under the same mode, face by face
            pr = by["s", mode].vs_teacher
            assert pr.sha256 == T and pr.n == 20 and pr.diff == 0 and pr.a_only == pr.b_only == 0
        assert rep.release_candidate.name == "s" and rep.release_candidate.tta == want
        assert by["s", "flip"].passed == (want == "flip") and by["s", "none"].passed
        if want == "none":
            assert [c.check.split(" (")[0] for c in by["s", "flip"].verdict.violations] == ["whole frame at 30 Hz"]
        again = ProfileReport.from_dict(json.loads((tmp_path / prof.name / "profile.json").read_text()), "report")
        chosen = release.choose(again)
        assert (chosen.name, chosen.tta) == ("s", want)
        assert release.choose(again, "s@none").tta == "none"
        with pytest.raises(release.ReleaseError, match="NAME@MODE"):
            release.choose(again, "s")
        md = markdown(again, {})
        assert "| `s` @ none | int8 |" in md and f"TTA {want}" in md
        assert again.several_tta and [again.label(r) for r in again.artifacts] == ["t@flip", "t@none", "s@flip",
                                                                                    "s@none"]
    one = replace(again, artifacts=[r for r in again.artifacts if r.tta == "none"])
    assert not one.several_tta and [one.label(r) for r in one.artifacts] == ["t", "s"]  # one mode: bare names
    with pytest.raises(release.ReleaseError, match="did not pass"):
        release.choose(again, "s@flip")
    with pytest.raises(ValueError, match="'flop' is not a test-time augmentation"):
        run.parse_tta("flip,flop")
    assert run.parse_tta("none, flip,none") == ("none", "flip")


def _fake_raw(face_ms: list[float], rss: float, other: float) -> dict:
    """A latency worker's output with the given face timings (the other series reuse them)."""
    return {"samples_face_ms": list(face_ms), "samples_frame_ms": [4 * x for x in face_ms],
            "samples_model_only_ms": [0.5 * x for x in face_ms], "faces": 4, "load_s": 0.1 + rss / 1000,
            "runtime": {"onnxruntime": "test"}, "rss_baseline_mb": 10.0, "rss_classifier_mb": rss - 5,
            "rss_peak_mb": rss, "crop": [48, 48], "pipeline": None,
            "host": {"cpu": "test cpu", "isa": ["avx2"], "machine": "x86_64", "cpu_count": 2, "affinity": [0, 1],
                     "loadavg_1m": 0.5, "pinned": [0, 1], "other_cpus": other}}


def test_interleaved_rounds_take_turns_and_pool(tmp_path, chain, monkeypatch):
    """``measure_interleaved``: round-major order (every artifact once per round), each round a share of the
    profile's runs, samples pooled, each round's face median kept, the worst round's memory and load; an
    artifact whose round fails is not timed again and its result is the error; one round is the plain series."""
    import numpy as np

    from profiles import measure as meas

    prof = load_profile(write_profile(tmp_path / "p.toml"))
    calls = []

    def fake_worker(kind, spec, work_dir, tag, timeout):
        calls.append((tag, spec["measure"], spec["frame"]["frames"]))
        i = int(tag.rsplit(".r", 1)[1]) if ".r" in tag else 0
        if "fixture_teacher" in tag and i == 1:
            raise meas.MeasureError("worker died")
        return _fake_raw([1.0 + i + 0.01 * k for k in range(20)], rss=30.0 + i, other=0.1 * i)

    monkeypatch.setattr(meas, "_run_worker", fake_worker)
    jobs = [(chain["int8"], "none"), (chain["teacher"], "none")]
    got = meas.measure_interleaved(jobs, prof, None, tmp_path / "w", 3)
    tags = [t for t, _, _ in calls]
    q, t = meas._tag(chain["int8"], "none"), meas._tag(chain["teacher"], "none")
    assert tags == [f"{q}.r0", f"{t}.r0", f"{q}.r1", f"{t}.r1", f"{q}.r2"]  # the teacher stops after its failure
    assert calls[0][1] == {"warmup": 3, "runs": 14, "runs_frame": 14, "max_seconds": 5.0 / 3, "min_runs": 14}
    assert calls[0][2] == 7  # 20 whole frames over 3 rounds: at least the whole pooled
    rec, err = got
    assert isinstance(err, meas.MeasureError) and "worker died" in str(err)
    L = rec.latency
    assert L.rounds == 3 and L.face.runs == L.frame.runs == 60
    assert L.round_face_median_ms == pytest.approx([1.095, 2.095, 3.095])
    # rounds 1.0-1.19, 2.0-2.19, 3.0-3.19 ms: the iid order-statistic CI sits in the top round; resampling whole
    # rounds reaches down to a draw of the fastest ones, so the drift is in the interval
    assert L.face.p95_ci95_low_ms > 3.0 and L.face.p95_round_ci95_low_ms < 2.2
    assert L.face.p95_round_ci95_low_ms <= L.face.p95_ms <= L.face.p95_round_ci95_high_ms <= 3.19
    assert L.frame.p95_round_ci95_low_ms is not None
    assert L.face.median_ms == pytest.approx(float(np.median([1.0 + i + 0.01 * k for i in range(3)
                                                              for k in range(20)])))
    assert L.rss_peak_mb == rec.rss_peak_mb == 32.0 and L.host.other_cpus == pytest.approx(0.2)
    assert L.load_s == pytest.approx(0.131)  # the median round's
    assert Measurement.from_dict(rec.to_dict(), "round trip") == rec
    calls.clear()
    (one,) = meas.measure_interleaved(jobs[:1], prof, None, tmp_path / "w1", 1)
    assert [t for t, _, _ in calls] == [q] and calls[0][1]["runs"] == prof.measure.runs
    assert one.latency.rounds is None and "rounds" not in one.latency.to_dict()  # a plain series, as before
    assert one.latency.face.p95_round_ci95_low_ms is None and "p95_round_ci95_low_ms" not in one.latency.face.to_dict()
    with pytest.raises(ValueError, match="rounds"):
        meas.measure_interleaved(jobs, prof, None, tmp_path / "w0", 0)


def test_rounds_must_be_a_whole_number_of_at_least_one(tmp_path, chain, caplog):
    rc = run.main([str(chain["int8"].path), "--profile", str(write_profile(tmp_path / "p.toml")), "--out",
                   str(tmp_path / "o"), "--rounds", "0"])
    assert rc == 2 and "--rounds 0: give a whole number >= 1" in caplog.text
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_profile_run_in_interleaved_rounds_of_a_release_bundle(tmp_path, chain, fer_dir, profiled):
    """A release bundle folder profiled as its source artifact, its teacher and parent found through the manifest's
    lineage; ``--rounds 3`` end to end: three real workers per artifact, pooled series as long as one run's, each
    round's face median in the record, the report says the figures were interleaved."""
    from export import release

    bundle = release.release(profiled["out"] / "profile.json", tmp_path / "bundle", which="fixture_student_int8")
    prof = load_profile(write_profile(tmp_path / "p.toml"))
    out = tmp_path / "out"
    rc = run.main([str(bundle), "--profile", str(tmp_path / "p.toml"), "--data", str(fer_dir),
                   "--search", str(chain["teacher"].path.parent), "--out", str(out), "--rounds", "3"])
    assert rc == 0
    rep = json.loads((out / "profile.json").read_text())
    assert [r["name"] for r in rep["artifacts"]] == ["fixture_teacher", "fixture_student", "fixture_student_int8"]
    q = rep["artifacts"][2]
    assert q["path"] == str((bundle / "model.onnx").resolve()) and q["sha256"] == chain["int8"].sha256
    assert q["vs_teacher"]["name"] == "fixture_teacher" and q["vs_parent"]["name"] == "fixture_student"
    for r in rep["artifacts"]:
        L = r["latency"]
        assert L["rounds"] == 3 and len(L["round_face_median_ms"]) == 3
        assert L["face"]["p95_round_ci95_low_ms"] <= L["face"]["p95_ms"] <= L["face"]["p95_round_ci95_high_ms"]
        assert L["pipeline"]["total"]["p95_round_ci95_high_ms"] >= L["pipeline"]["total"]["p95_ms"]
        assert L["face"]["runs"] >= prof.measure.min_runs and L["pipeline"]["total"]["runs"] >= prof.frame.frames
        assert sorted(p.name for p in (out / "work").glob(f"*{r['sha256'][:12]}*.latency.spec.json")) == \
            [f"{r['name']}-{r['sha256'][:12]}.r{i}.latency.spec.json" for i in range(3)]
    md = (out / "profile.md").read_text()
    assert "Timed in 3 interleaved rounds" in md and "round medians ms" in md and "p95 CI over rounds" in md
