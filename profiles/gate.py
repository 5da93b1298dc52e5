"""The release gate: one verdict per measured artifact against a robot profile.

Every limit of the profile is checked and every violation is listed with its observed value, the limit and what to
try next; host problems that make the measurement itself unrepresentative (a busy host, fewer cores than the profile,
an ISA unlike the robot's) are warnings unless the profile's ``measure.host_isa_must_match`` makes ISA a limit.
The verdict and its checks are :class:`models.measurement.Verdict` and ``Check``: they travel with the measurement
into the report and the release manifest.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from models.measurement import Check, Measurement, Paired, Verdict
from profiles.profile import RobotProfile


class GateError(RuntimeError):
    """No artifact passed the gate; the message lists every artifact's violations."""

    def __init__(self, profile: str, verdicts: list[Verdict]):
        self.verdicts = verdicts
        lines = [f"no artifact passes profile {profile!r} ({len(verdicts)} measured):"]
        for v in verdicts:
            lines.append(f"  {v.name} ({v.sha256[:12]}):")
            lines += [f"    - {c}" for c in v.violations]
        super().__init__("\n".join(lines))


def _drop_check(label: str, pair: Paired | None, limit: float | None, level: int, required: bool,
                suggestion: str) -> Check | None:
    if limit is None:
        return None
    if pair is None:
        if not required:
            return None
        return Check(f"paired drop vs {label}", "not measured", limit, "", False,
                     f"the {label} is in the lineage but was not measured; include its artifact record in the run")
    drop_hi = -pair.ci(level)[0]  # upper bound of (reference - candidate)
    return Check(f"paired drop vs {label} ({level}% CI upper bound, McNemar p={pair.mcnemar_p:.3g}, "
                 f"point {-pair.diff:+.4f})", round(drop_hi, 6), limit, "", drop_hi <= limit, suggestion)


ACCURACY_CHECKS = ("accuracy", "recall ", "paired drop vs ")  # the checks that measure faces, not the machine
OTHERS_WARN = 0.1  # warn when other processes took more than this share of the pinned cores during a latency run


def gate(rec: Measurement, profile: RobotProfile, teacher: Paired | None = None, parent: Paired | None = None, *,
         teacher_expected: bool = False, parent_expected: bool = False, embedded: bool = False) -> Verdict:
    """Verdict for one measurement (from :func:`profiles.measure.measure_latency` and ``add_accuracy``).

    ``teacher``/``parent`` compare it with its teacher/parent as the reference;
    ``*_expected`` says the lineage has one, so a missing comparison is a violation rather than not applicable.
    ``embedded``: accuracy was measured on the embedded default (drawn faces), which says nothing about real faces:
    the accuracy checks are then reported as warnings, and only the machine's checks (size, memory, latency,
    frame) gate — a fresh clone's ``nox -s distill`` then ``nox -s profile`` ends with an artifact that would ship.
    """
    checks: list[Check] = []
    warnings: list[str] = []
    b, lat, acc_spec = profile.budget, profile.latency, profile.accuracy
    level = acc_spec.ci_level

    if rec.error:
        checks.append(Check("measurement", rec.error.splitlines()[0][:300], "completes", "", False,
                            "see the error; the profile's JSON has the subprocess's stderr tail"))
    checks.append(Check("runtime", rec.kind, "onnx", "", rec.kind == "onnx",
                        "the robot runs onnxruntime only: export it (export.onnx_export) and quantize it"))
    size = rec.size.mb
    checks.append(Check(f"model file (budget {b.model_file_mb:g} MB less {b.detector_files_mb:g} MB of detector files;"
                        f" {rec.size.mib:.2f} MiB)", round(size, 4), round(b.classifier_mb, 4), "MB",
                        bool(size <= b.classifier_mb), "quantize to int8 (about 4x smaller) or prune channels"))
    rss = rec.rss_peak_mb
    checks.append(Check("peak RSS", None if rss is None else round(rss, 1), b.ram_mb, "MB",
                        rss is not None and rss <= b.ram_mb,
                        "smaller model or batch; onnxruntime: disable the CPU memory arena"))
    L = rec.latency
    face, frame = (None, None) if L is None else (L.face.p95_ms, L.frame.p95_ms)
    checks.append(Check("latency per face, batch 1, p95", None if face is None else round(face, 3), lat.face_p95_ms,
                        "ms", face is not None and face <= lat.face_p95_ms,
                        "int8 quantization, pruning, or a smaller input size"))
    n = lat.faces_per_frame if L is None else L.frame.faces
    checks.append(Check(f"latency per frame, {n} faces, p95", None if frame is None else round(frame, 3),
                        lat.frame_p95_ms, "ms", frame is not None and frame <= lat.frame_p95_ms,
                        "int8 quantization, pruning, or classify fewer faces per frame"))
    fs = profile.frame
    if fs.rate_hz:
        pl = None if L is None else L.pipeline
        whole = None if pl is None else pl.total.p95_ms
        w, h = fs.size
        checks.append(Check(f"whole frame at {fs.rate_hz:g} Hz ({w}x{h}, {fs.detector if pl is None else pl.detector}@"
                            f"{fs.detect_width or w} px, {fs.faces} faces: detect + crop + classify + track + draw), "
                            f"p95", "not measured" if whole is None else round(whole, 3), round(fs.budget_ms, 3),
                            "ms", whole is not None and whole <= fs.budget_ms,
                            "detect at a lower frame.detect_width, detect every k-th frame (ferry-robot "
                            "--detect-every), or a faster classifier (int8, pruning, no TTA)"
                            if whole is not None else "only ONNX artifacts run the runtime's frame; export it"))
        if pl and pl.detector != fs.detector:
            warnings.append(f"the profile's detector {fs.detector!r} is unavailable on this host's OpenCV; the whole "
                            f"frame was measured with {pl.detector!r}")
        if pl and pl.detected_mean < fs.faces:
            warnings.append(f"the detector found {pl.detected_mean:.2f} of {fs.faces} pasted faces per frame on "
                            f"average ({pl.faces_source}); the missed ones were classified from their pasted "
                            f"boxes, so every frame classified {fs.faces}")

    acc = rec.accuracy
    if acc is None:
        checks.append(Check("accuracy", "not measured", acc_spec.floor, "", False,
                            "pass --data DIR (FER2013 with test/<class>/*.jpg) or set FER2013_DIR"))
    else:
        low = acc.ci(level)[0]
        checks.append(Check(f"accuracy {level}% CI lower bound (Wilson, n={acc.n}, point {acc.accuracy:.4f})",
                            round(low, 6), acc_spec.floor, "", low >= acc_spec.floor,
                            "distil longer, prune less, or calibrate int8 on more images"))
        for label, r in acc.per_class.items():
            lo, hi = r.ci(level)
            v = {"point": r.recall, "ci_low": lo, "ci_high": hi}[acc_spec.recall_bound]
            ok = v == v and v >= acc_spec.recall_floor  # NaN (empty class) fails
            bound = "" if acc_spec.recall_bound == "point" else f" {level}% CI {acc_spec.recall_bound}"
            checks.append(Check(f"recall {label}{bound} (n={r.n})", round(v, 6), acc_spec.recall_floor, "", ok,
                                f"class-weighted loss or oversampling of {label}; its n={r.n} makes the "
                                f"estimate noisy"))
    for c in (_drop_check("teacher", teacher, acc_spec.max_drop_vs_teacher, level, teacher_expected,
                          "distil longer/with a higher temperature, or prune less"),
              _drop_check("parent", parent, acc_spec.max_drop_vs_parent, level, parent_expected,
                          "int8: calibrate on more/representative images, per-channel weights, or exclude "
                          "sensitive layers from quantization")):
        if c is not None:
            checks.append(c)

    host = None if L is None else L.host
    if host is not None:
        isa = set(host.isa)
        extra = sorted(isa & set(profile.cpu.isa_absent))
        missing = sorted(set(profile.cpu.isa_required) - isa)
        if extra or missing:
            msg = (f"host {host.cpu} ISA differs from the profile's assumption ({profile.cpu.model}): "
                   f"has {extra or '-'} that the target lacks, lacks {missing or '-'}; latency is not representative, "
                   f"and neither is int8 accuracy (AVX2 without VNNI runs U8S8 through VPMADDUBSW, which can "
                   f"saturate; a VNNI host hides that)")
            if profile.measure.host_isa_must_match:
                checks.append(Check("host ISA", sorted(isa), f"required {list(profile.cpu.isa_required)}, absent "
                                    f"{list(profile.cpu.isa_absent)}", "", False,
                                    "measure on a host like the robot (lscpu: " + profile.cpu.verify + ")"))
            else:
                warnings.append(msg)
        pinned = host.pinned or []
        if len(pinned) < profile.cpu.cores:
            warnings.append(f"measured on {len(pinned)} core(s), the profile has {profile.cpu.cores}: "
                            f"latency is pessimistic")
        cores = len(pinned or [1])
        if host.other_cpus is not None:  # measured: other processes' CPU time on the pinned cores during the run
            if host.other_cpus > OTHERS_WARN * cores:
                warnings.append(f"other processes used {host.other_cpus:.2f} of the {cores} pinned core(s) during "
                                f"the latency run: latency is pessimistic, rerun on an idle host")
        elif host.loadavg_1m > 0.5 * cores:  # a report from before other_cpus: the 1-minute load average, which
            # also counts the run's own threads
            warnings.append(f"host load average {host.loadavg_1m} on {len(pinned)} pinned core(s) during the "
                            f"latency run: other work competed; latency is pessimistic, rerun on an idle host")
    if embedded:
        faces = [c for c in checks if c.check.startswith(ACCURACY_CHECKS)]
        checks = [c for c in checks if c not in faces]
        warnings += [f"embedded default data (not gated): {c}" for c in faces if not c.ok]
        warnings.append(f"accuracy measured on the embedded default ({len(faces)} checks not gated): pass --data "
                        f"DIR (FER2013) for figures that mean something")
    passed = all(c.ok for c in checks)
    return Verdict(rec.name, rec.sha256, passed, tuple(checks), tuple(warnings))


@dataclass(frozen=True)
class Ranking:
    """Order of passing artifacts for release: highest CI lower bound, then smallest file, then fastest p95."""

    level: int = 98
    order: tuple[str, ...] = field(default=("ci_low desc", "size_bytes asc", "face_p95_ms asc"))

    def key(self, rec: Measurement) -> tuple[float, int, float]:
        return (-rec.accuracy.ci(self.level)[0], rec.size.bytes, rec.latency.face.p95_ms)


def best(records: list[Measurement], level: int = 98) -> Measurement | None:
    """The passing record to release (records carry their ``verdict``), or None when none passed."""
    passing = [r for r in records if r.passed]
    if not passing:
        return None
    return sorted(passing, key=Ranking(level).key)[0]
