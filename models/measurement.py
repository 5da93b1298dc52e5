"""Typed records of a measurement, from ``profiles.measure`` through the gate and the report to the release bundle.

A :class:`Measurement` is one artifact measured against a robot profile (size, latency, accuracy, the paired
comparisons and the gate's :class:`Verdict`); a :class:`ProfileReport` is the ``profile.json`` that ``nox -s
profile`` writes and ``nox -s release`` reads. ``to_dict()`` is the one place a record becomes JSON and
``from_dict()`` the one place JSON becomes a record: keys in field order, so a report reads back byte for byte.
``from_dict`` collects every unknown key, missing key and wrong type of the whole record into one
:class:`MeasurementError` that names the file and each field (``artifacts[3].accuracy.ci98_low: expected a number``).
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

REPORT_FORMAT = "ferry.profile/1"
R = TypeVar("R", bound="_Record")


class MeasurementError(ValueError):
    """A measurement record or profile report does not fit its schema (names the file and every bad field)."""


# ---------------------------------------------------------------------------------------------------------- JSON
class _Record:
    """JSON for the records below: one key per field, in field order; a field named in ``OMIT_NONE`` is left out
    while it is None. Reading refuses unknown keys, a missing key of a field without a default, and wrong types."""

    OMIT_NONE: ClassVar[tuple[str, ...]] = ()
    NOUN: ClassVar[str] = ""  # what the error message says it is not (default: "a <class> record")

    def to_dict(self) -> dict[str, Any]:
        return {f.name: _encode(v) for f in dataclasses.fields(self)
                if (v := getattr(self, f.name)) is not None or f.name not in self.OMIT_NONE}

    @classmethod
    def from_dict(cls: type[R], d: Any, where: str = "record") -> R:
        """The record in ``d``; MeasurementError names ``where`` (the file) and every field that does not fit."""
        problems: list[str] = []
        out = cls._parse(d, "", problems)
        if problems:
            raise MeasurementError(f"{where}: not {cls.NOUN or f'a {cls.__name__} record'}: " + "; ".join(problems))
        return out

    @classmethod
    def _parse(cls: type[R], d: Any, path: str, problems: list[str]) -> R | None:
        if not isinstance(d, dict):
            problems.append(f"{path or 'the record'}: expected an object, got {_show(d)}")
            return None
        before = len(problems)
        fields = dataclasses.fields(cls)
        unknown = sorted(set(d) - {f.name for f in fields})
        if unknown:
            problems.append(f"{path or 'the record'}: unknown key(s) {unknown}")
        hints = _hints(cls)
        kwargs = {}
        for f in fields:
            key = _key(path, f.name)
            if f.name in d:
                kwargs[f.name] = _value(hints[f.name], d[f.name], key, problems)
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                problems.append(f"{key}: missing")
        return cls(**kwargs) if len(problems) == before else None


def _key(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _encode(v: Any) -> Any:
    if isinstance(v, _Record):
        return v.to_dict()
    if isinstance(v, (list, tuple)):
        return [_encode(x) for x in v]
    if isinstance(v, dict):
        return {k: _encode(x) for k, x in v.items()}
    return v


def _show(v: Any) -> str:
    text = repr(v)
    return f"{type(v).__name__} {text if len(text) <= 60 else text[:57] + '...'}"


_SCALARS = {  # what JSON value fits an annotation: an int is a number, a bool is not
    bool: ("true/false", lambda v: isinstance(v, bool)),
    int: ("an integer", lambda v: isinstance(v, int) and not isinstance(v, bool)),
    float: ("a number", lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)),
    str: ("a string", lambda v: isinstance(v, str)),
}


def _value(t: Any, v: Any, path: str, problems: list[str]) -> Any:
    """``v`` checked against the annotation ``t`` (JSON values are kept as they are: an int stays an int)."""
    origin, args = typing.get_origin(t), typing.get_args(t)
    if origin in (typing.Union, types.UnionType):
        if v is None and type(None) in args:
            return None
        (inner,) = (a for a in args if a is not type(None))
        return _value(inner, v, path, problems)
    if origin is list:
        if not isinstance(v, list):
            problems.append(f"{path}: expected a list, got {_show(v)}")
            return None
        return [_value(args[0], x, f"{path}[{i}]", problems) for i, x in enumerate(v)]
    if origin is dict:
        if not isinstance(v, dict):
            problems.append(f"{path}: expected an object, got {_show(v)}")
            return None
        return {k: _value(args[1], x, f"{path}.{k}", problems) for k, x in v.items()}
    if isinstance(t, type) and issubclass(t, _Record):
        return t._parse(v, path, problems)
    if t is Any:
        return v
    noun, fits = _SCALARS[t]
    if not fits(v):
        problems.append(f"{path}: expected {noun}, got {_show(v)}")
    return v


# ---------------------------------------------------------------------------------------------------------- parts
@dataclass(frozen=True)
class Size(_Record):
    """The model's files on disk: the .onnx and any external-data files it names; MB = 10^6 B, MiB = 2^20 B."""
    bytes: int
    mb: float
    mib: float
    files: list[str]


@dataclass(frozen=True)
class ModelIO(_Record):
    """An ONNX graph's inputs and outputs; ``output_kind`` is "probabilities" when it ends in Softmax."""
    input: str | None
    inputs: list[str]
    output: str | None
    outputs: list[str]
    output_kind: str
    opset: list[dict[str, Any]]


@dataclass(frozen=True)
class Host(_Record):
    """The measuring host (``profiles.measure.host_info``); ``pinned``: the CPUs a measurement ran on;
    ``other_cpus``: CPUs' worth of other processes' work on them during it (``ferry.hostinfo.CpuClock``; None in
    reports written before it was measured, which have only the 1-minute load average, read at the end);
    ``cpu_id``: vendor, family, model, stepping (``ferry.hostinfo.cpu_id``; None in reports before 2026-12-25 and
    where /proc/cpuinfo lacks them)."""
    cpu: str
    isa: list[str]
    machine: str
    cpu_count: int
    affinity: list[int]
    loadavg_1m: float
    cores_requested: int | None = None
    pinned: list[int] | None = None
    other_cpus: float | None = None
    cpu_id: str | None = None

    OMIT_NONE = ("cores_requested", "pinned", "other_cpus", "cpu_id")


@dataclass(frozen=True, kw_only=True)
class Timing(_Record):
    """A series of timings (``ferry.stats.latency_summary``): percentiles and a distribution-free CI of the p95;
    timed in interleaved rounds, also the p95's round-bootstrap CI (rounds resampled whole: drift included)."""
    runs: int
    median_ms: float
    p95_ms: float
    p99_ms: float
    mean_ms: float
    min_ms: float
    max_ms: float
    p95_ci95_low_ms: float
    p95_ci95_high_ms: float
    p95_rel_halfwidth: float
    p95_round_ci95_low_ms: float | None = None  # None: one round (``ferry.stats.round_bootstrap_p95_ci``)
    p95_round_ci95_high_ms: float | None = None

    OMIT_NONE = ("p95_round_ci95_low_ms", "p95_round_ci95_high_ms")


@dataclass(frozen=True, kw_only=True)
class FrameTiming(Timing):
    """Batch-N timings: one call classifies ``faces`` crops."""
    faces: int


@dataclass(frozen=True)
class WholeFrame(_Record):
    """The runtime's whole frame (detect, crop, classify ``faces`` faces, track, draw), timed per stage."""
    total: Timing
    detect: Timing
    preprocess: Timing
    classify: Timing
    render: Timing
    faces: int
    detector: str
    detect_width: int  # 0: detection at full resolution
    size: list[int]  # [width, height]
    faces_source: str
    detected_mean: float  # faces the detector found per frame (missed ones are classified from their pasted boxes)
    rate_hz: float
    opencv: str
    opencv_threads: int


@dataclass(frozen=True)
class Latency(_Record):
    """The latency worker's figures: batch 1 (``face``), batch N (``frame``), the session call alone, the whole
    frame (ONNX only), load time and RSS; raw timings are in the ``timings`` .npz. Timed in interleaved rounds
    (``profiles.measure.measure_interleaved``), the series are the rounds' pooled samples."""
    load_s: float
    runtime: dict[str, Any]
    rss_baseline_mb: float
    rss_classifier_mb: float
    rss_peak_mb: float
    crop: list[int]
    pipeline: WholeFrame | None
    host: Host
    face: Timing
    frame: FrameTiming
    face_model_only: Timing | None
    timings: str
    rounds: int | None = None  # timed in this many interleaved rounds (``profiles.run --rounds``); None: one series
    round_face_median_ms: list[float] | None = None  # each round's face median: the host's drift over the run

    OMIT_NONE = ("rounds", "round_face_median_ms")


@dataclass(frozen=True)
class ClassRecall(_Record):
    """Recall of one true class with its Wilson interval at 98 % (``ci_low``/``ci_high``) and at 95 %."""
    n: int
    correct: int
    recall: float  # NaN for an empty class
    ci_low: float
    ci_high: float
    ci95_low: float
    ci95_high: float

    def ci(self, level: int) -> tuple[float, float]:
        return (self.ci_low, self.ci_high) if level == 98 else (self.ci95_low, self.ci95_high)


@dataclass(frozen=True, kw_only=True)
class Accuracy(_Record):
    """Accuracy on the test split with Wilson and normal CIs, per-class recall, macro-F1 and the confusion matrix
    (rows: true label, columns: predicted, in ``labels`` order)."""
    n: int
    correct: int
    accuracy: float
    ci95_low: float
    ci95_high: float
    ci98_low: float
    ci98_high: float
    normal_ci95_low: float
    normal_ci95_high: float
    normal_ci98_low: float
    normal_ci98_high: float
    per_class_recall: dict[str, float]
    macro_f1: float
    confusion: list[list[int]]
    labels: list[str]
    per_class: dict[str, ClassRecall]
    data: str
    data_hash: str
    split: str
    wall_s: float
    scores_are: str
    tta: str
    rows_sum_to_one: bool | None = None  # ONNX logits only: whether the "logits" look like probabilities
    host: Host

    OMIT_NONE = ("rows_sum_to_one",)

    def ci(self, level: int) -> tuple[float, float]:
        """The Wilson interval at ``level`` % (95 or 98)."""
        return (self.ci98_low, self.ci98_high) if level == 98 else (self.ci95_low, self.ci95_high)

    def normal_ci(self, level: int) -> tuple[float, float]:
        return (self.normal_ci98_low, self.normal_ci98_high) if level == 98 else (self.normal_ci95_low,
                                                                                   self.normal_ci95_high)


@dataclass(frozen=True)
class Paired(_Record):
    """A candidate against a reference (its teacher or parent) on the same images: exact McNemar p and the CI of
    ``diff`` = acc(candidate) - acc(reference); ``a_only``/``b_only``: faces only the reference/candidate got."""
    name: str  # the reference's
    stage: str
    sha256: str
    n: int
    a_only: int
    b_only: int
    diff: float
    diff_ci95_low: float
    diff_ci95_high: float
    diff_ci98_low: float
    diff_ci98_high: float
    mcnemar_p: float
    unmatched: int
    agreement: float

    def ci(self, level: int) -> tuple[float, float]:
        return (self.diff_ci98_low, self.diff_ci98_high) if level == 98 else (self.diff_ci95_low,
                                                                               self.diff_ci95_high)


# ---------------------------------------------------------------------------------------------------------- gate
@dataclass(frozen=True)
class Check(_Record):
    """One limit of the profile: what was observed, the limit, and what to try when it fails."""
    check: str
    observed: Any
    limit: Any
    unit: str = ""
    ok: bool = True
    suggestion: str = ""

    def __str__(self) -> str:
        obs = f"{self.observed:.4g}" if isinstance(self.observed, float) else str(self.observed)
        lim = f"{self.limit:.4g}" if isinstance(self.limit, float) else str(self.limit)
        u = f" {self.unit}" if self.unit else ""
        return f"{self.check}: observed {obs}{u}, limit {lim}{u}" + (f" — {self.suggestion}" if self.suggestion else "")


@dataclass(frozen=True)
class _VerdictJSON(_Record):
    name: str
    sha256: str
    verdict: str
    violations: list[Check]
    checks: list[Check]
    warnings: list[str]
    summary: str


@dataclass(frozen=True)
class Verdict(_Record):
    """The gate's verdict on one measurement: every check, the warnings, passed = every check ok. In JSON the
    violations and the summary are written beside the checks; they are derived from them when read back."""
    name: str
    sha256: str
    passed: bool
    checks: tuple[Check, ...] = ()
    warnings: tuple[str, ...] = ()

    @property
    def violations(self) -> tuple[Check, ...]:
        return tuple(c for c in self.checks if not c.ok)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "sha256": self.sha256, "verdict": "pass" if self.passed else "fail",
                "violations": [c.to_dict() for c in self.violations], "checks": [c.to_dict() for c in self.checks],
                "warnings": list(self.warnings), "summary": self.summary()}

    def summary(self) -> str:
        if self.passed:
            return "pass"
        return "fail: " + "; ".join(str(c) for c in self.violations)

    @classmethod
    def _parse(cls, d: Any, path: str, problems: list[str]) -> Verdict | None:
        raw = _VerdictJSON._parse(d, path, problems)
        if raw is None:
            return None
        if raw.verdict not in ("pass", "fail") or (raw.verdict == "pass") != all(c.ok for c in raw.checks):
            problems.append(f"{_key(path, 'verdict')}: {raw.verdict!r} does not follow from its checks "
                            f"({sum(not c.ok for c in raw.checks)} of {len(raw.checks)} failed)")
            return None
        return cls(raw.name, raw.sha256, raw.verdict == "pass", tuple(raw.checks), tuple(raw.warnings))


# ---------------------------------------------------------------------------------------------------------- record
@dataclass(frozen=True, kw_only=True)
class Measurement(_Record):
    """Every figure of one artifact against a robot profile (:mod:`profiles.measure`), then its paired
    comparisons and verdict (``profiles.run``) and whether it is on the Pareto frontier (``profiles.report``).

    A failed measurement (``error`` set, :func:`profiles.measure.failed_record`) has no latency (written ``{}``) and
    its JSON leaves out the measured-only keys (counts_source, labels, measure_wall_s, and tta when it is "none",
    so a run over several modes still says which mode failed)."""
    name: str
    stage: str
    kind: str  # "onnx" | "torch"; a failed record: the file's suffix
    path: str
    tta: str = "none"  # the test-time augmentation measured (ferry_robot.tta)
    sha256: str
    parent_sha256: str | None
    lineage: list[dict[str, str]]
    preprocessing: dict[str, Any]
    size: Size
    io: ModelIO | None = None  # ONNX only
    params: int | None
    macs: int | None
    counts_source: str | None = None  # "record", "onnx graph" or "record + onnx graph"
    labels: list[str] = field(default_factory=list)  # output order
    latency: Latency | None = None
    rss_peak_mb: float | None
    accuracy: Accuracy | None = None  # None: measured without data
    preds: str | None = None  # per-item predictions (.npz) for the paired comparisons
    measure_wall_s: float | None = None
    error: str | None = None
    vs_teacher: Paired | None = None
    vs_parent: Paired | None = None
    verdict: Verdict | None = None
    pareto: bool = False

    OMIT_NONE = ("io", "accuracy", "preds", "error", "verdict")
    NOUN = "a measurement record"
    MEASURED_ONLY: ClassVar[tuple[str, ...]] = ("tta", "counts_source", "labels", "measure_wall_s")

    @property
    def passed(self) -> bool:
        """Gated and passed."""
        return self.verdict is not None and self.verdict.passed

    def to_dict(self) -> dict[str, Any]:
        d = super().to_dict()
        if self.latency is None:
            d["latency"] = {}
        if self.error is not None:
            for key in self.MEASURED_ONLY:
                if key != "tta" or self.tta == "none":
                    del d[key]
        return d

    @classmethod
    def _parse(cls, d: Any, path: str, problems: list[str]) -> Measurement | None:
        if isinstance(d, dict) and d.get("latency") == {}:
            d = {**d, "latency": None}
        return super()._parse(d, path, problems)


@dataclass(frozen=True)
class ReleaseCandidate(_Record):
    """The passing measurement the profile chose to ship (``profiles.gate.best``): an artifact and the TTA mode it
    was measured and passed under (None in reports written before a run could measure several modes: then the
    report's one mode)."""
    name: str
    sha256: str
    path: str
    tta: str | None = None

    OMIT_NONE = ("tta",)


@dataclass(frozen=True, kw_only=True)
class ProfileReport(_Record):
    """``profile.json``: every measurement of one ``nox -s profile`` run, the profile it was gated against (its
    TOML's values, file and sha256), the host, and the release candidate (None: nothing passed)."""
    format: str = REPORT_FORMAT
    created: str
    profile: dict[str, Any]
    data: str | None
    embedded_default: bool = False  # measured on the embedded default (drawn faces), not FER2013
    host: Host
    command: str | None
    tta: str = "none"
    artifacts: list[Measurement]
    release_candidate: ReleaseCandidate | None

    NOUN = "a profile report"

    @property
    def several_tta(self) -> bool:
        """The run measured several TTA modes (``--tta flip,none``): each (artifact, mode) is its own record, and a
        record is named with its mode."""
        return len({r.tta for r in self.artifacts}) > 1

    def label(self, r: Measurement, sep: str = "@") -> str:
        """``r``'s name, with ``{sep}{mode}`` when the run measured several modes (``export.release --artifact``
        takes the ``NAME@MODE`` form)."""
        return f"{r.name}{sep}{r.tta}" if self.several_tta else r.name

    @classmethod
    def _parse(cls, d: Any, path: str, problems: list[str]) -> ProfileReport | None:
        before = len(problems)
        if isinstance(d, dict) and d.get("format") != REPORT_FORMAT:
            problems.append(f"{_key(path, 'format')}: {d.get('format')!r}, expected {REPORT_FORMAT!r}")
        report = super()._parse(d, path, problems)
        problems += [f"{_key(path, f'artifacts[{i}]')}.verdict: missing (the profile gates every record)"
                     for i, r in enumerate(report.artifacts if report else ()) if r.verdict is None]
        return report if len(problems) == before else None
