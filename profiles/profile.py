"""Robot resource profiles: what a deployable FER model may cost on a target machine, loaded from TOML.

A profile is a frozen dataclass tree read with :func:`ferry.config.load_toml`, so unknown keys and wrong types are
errors that name the key and the file; value checks (ranges, allowed names) run in ``__post_init__`` and are
collected into one :class:`ProfileError`. ``profiles/tiago_pp.toml`` is the PAL Tiago++; ``profiles/laptop.toml``
a developer laptop.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Optional

from ferry.config import ConfigError, load_toml
from ferry.hostinfo import ISA_FLAGS

PROFILE_DIR = Path(__file__).parent
CI_LEVELS = (95, 98)
RECALL_BOUNDS = ("point", "ci_low", "ci_high")
KNOWN_ISA = ISA_FLAGS  # the flags a profile may name: the ones every measurement records


class ProfileError(ConfigError):
    """A profile's values are out of range (lists every problem with the value and what is allowed)."""


def _problems(errors: list[str], where: str) -> None:
    """Raise every problem at once; ``ferry.config.from_dict`` prefixes the file and table (``p.toml.budget: ...``),
    and re-raises it as a ConfigError."""
    if errors:
        raise ProfileError("; ".join(errors))


@dataclass(frozen=True)
class CpuSpec:
    cores: int = 2  # cores the classifier may use; measurements pin to this many and set intra_op_num_threads
    model: str = ""  # target CPU as assumed (the robot's, not the host's)
    isa_required: tuple[str, ...] = ("avx2",)  # instruction sets the target has
    isa_absent: tuple[str, ...] = ()  # instruction sets the target lacks (a host that has them measures optimistically)
    verify: str = ""  # command that checks the assumption on the target

    def __post_init__(self) -> None:
        errors = []
        if self.cores < 1:
            errors.append(f"cores must be >= 1, got {self.cores}")
        for key in ("isa_required", "isa_absent"):
            bad = [f for f in getattr(self, key) if f not in KNOWN_ISA]
            if bad:
                errors.append(f"{key} has unknown flag(s) {bad}; known (as in /proc/cpuinfo): {list(KNOWN_ISA)}")
        both = sorted(set(self.isa_required) & set(self.isa_absent))
        if both:
            errors.append(f"{both} listed as both required and absent")
        _problems(errors, "cpu")


@dataclass(frozen=True)
class BudgetSpec:
    model_file_mb: float = 150.0  # MB (10^6 bytes) for every model file on the robot, the face detector's included
    detector_files_mb: float = 0.0  # MB of that budget already taken by the face detector (Haar cascade XML)
    ram_mb: float = 512.0  # peak RSS (MB) of a process that loads the classifier and runs batch 1 and batch N

    def __post_init__(self) -> None:
        errors = []
        if not self.model_file_mb > 0:
            errors.append(f"model_file_mb must be > 0, got {self.model_file_mb}")
        if not 0 <= self.detector_files_mb < self.model_file_mb:
            errors.append(f"detector_files_mb must be in [0, model_file_mb={self.model_file_mb}), "
                          f"got {self.detector_files_mb}")
        if not self.ram_mb > 0:
            errors.append(f"ram_mb must be > 0, got {self.ram_mb}")
        _problems(errors, "budget")

    @property
    def classifier_mb(self) -> float:
        """What is left for the classifier's files."""
        return self.model_file_mb - self.detector_files_mb


@dataclass(frozen=True)
class LatencySpec:
    face_p95_ms: float = 15.0  # p95 of one face (batch 1): preprocessing + inference
    faces_per_frame: int = 4  # N faces in one frame, classified as one batch
    frame_p95_ms: float = 50.0  # p95 of one frame with N faces (batch N)

    def __post_init__(self) -> None:
        errors = []
        if not self.face_p95_ms > 0:
            errors.append(f"face_p95_ms must be > 0, got {self.face_p95_ms}")
        if self.faces_per_frame < 1:
            errors.append(f"faces_per_frame must be >= 1, got {self.faces_per_frame}")
        if not self.frame_p95_ms > 0:
            errors.append(f"frame_p95_ms must be > 0, got {self.frame_p95_ms}")
        _problems(errors, "latency")


DETECTORS = ("yunet", "haar")  # ferry_robot.detect's


@dataclass(frozen=True)
class FrameSpec:
    """The runtime's whole frame, as the robot runs it: detect on the camera frame, crop and classify ``faces``
    faces (one batch, the artifact's TTA), track, draw the overlay; p95 must fit one frame period."""

    rate_hz: float = 0.0  # frame-rate target: p95 end to end <= 1000 / rate_hz ms; 0 = not checked
    faces: int = 4  # faces classified per frame (the detector's, topped up with the pasted boxes it missed)
    detector: str = "yunet"  # "yunet" | "haar"
    detect_width: int = 320  # the frame is downscaled to this width before detection (0 = full resolution)
    size: tuple[int, int] = (640, 480)  # camera frame, width x height
    frames: int = 300  # timed frames (after measure.warmup // 5 untimed ones)

    def __post_init__(self) -> None:
        errors = []
        if self.rate_hz < 0:
            errors.append(f"rate_hz must be >= 0 (0 = not checked), got {self.rate_hz}")
        if self.faces < 1:
            errors.append(f"faces must be >= 1, got {self.faces}")
        if self.detector not in DETECTORS:
            errors.append(f"detector must be one of {list(DETECTORS)}, got {self.detector!r}")
        if self.detect_width < 0:
            errors.append(f"detect_width must be >= 0, got {self.detect_width}")
        if len(self.size) != 2 or min(self.size) < 160:
            errors.append(f"size must be [width, height], each >= 160, got {list(self.size)}")
        if self.frames < 20:
            errors.append(f"frames must be >= 20 for a p95, got {self.frames}")
        _problems(errors, "frame")

    @property
    def budget_ms(self) -> float:
        return 1000.0 / self.rate_hz if self.rate_hz else float("inf")


@dataclass(frozen=True)
class AccuracySpec:
    ci_level: int = 98  # the CI the floors apply to (Wilson; z98 = 2.33, z95 = 1.96)
    floor: float = 0.60  # the accuracy CI's lower bound must be >= floor
    max_drop_vs_teacher: float = 0.03  # upper bound of the paired CI of (teacher - model) must be <= this
    max_drop_vs_parent: Optional[float] = None  # same against the parent artifact (e.g. int8 vs fp32); None: not gated
    recall_floor: float = 0.25  # every class's recall (at recall_bound) must be >= this
    recall_bound: str = "point"  # "point" | "ci_low" | "ci_high" (Wilson at ci_level, per class n)

    def __post_init__(self) -> None:
        errors = []
        if self.ci_level not in CI_LEVELS:
            errors.append(f"ci_level must be one of {list(CI_LEVELS)}, got {self.ci_level}")
        for key in ("floor", "max_drop_vs_teacher", "recall_floor"):
            v = getattr(self, key)
            if not 0 <= v <= 1:
                errors.append(f"{key} must be in [0, 1], got {v}")
        if self.max_drop_vs_parent is not None and not 0 <= self.max_drop_vs_parent <= 1:
            errors.append(f"max_drop_vs_parent must be in [0, 1] or absent, got {self.max_drop_vs_parent}")
        if self.recall_bound not in RECALL_BOUNDS:
            errors.append(f"recall_bound must be one of {list(RECALL_BOUNDS)}, got {self.recall_bound!r}")
        _problems(errors, "accuracy")


@dataclass(frozen=True)
class MeasureSpec:
    warmup: int = 50  # untimed runs before timing
    runs: int = 1000  # timed runs at batch 1 (p99 needs ~1000)
    runs_frame: int = 300  # timed runs at batch N
    max_seconds: float = 60.0  # per latency series; stops early (after min_runs) for slow models
    min_runs: int = 100
    crop_size: int = 96  # side of the synthetic detector crop resized by the preprocessing (as on the robot)
    host_isa_must_match: bool = False  # True: a host whose ISA differs from the profile fails the gate

    def __post_init__(self) -> None:
        errors = []
        if self.warmup < 0:
            errors.append(f"warmup must be >= 0, got {self.warmup}")
        if self.min_runs < 20:
            errors.append(f"min_runs must be >= 20 for a p95, got {self.min_runs}")
        for key in ("runs", "runs_frame"):
            if getattr(self, key) < self.min_runs:
                errors.append(f"{key} must be >= min_runs={self.min_runs}, got {getattr(self, key)}")
        if not self.max_seconds > 0:
            errors.append(f"max_seconds must be > 0, got {self.max_seconds}")
        if self.crop_size < 8:
            errors.append(f"crop_size must be >= 8, got {self.crop_size}")
        _problems(errors, "measure")


@dataclass(frozen=True)
class RobotProfile:
    name: str
    description: str = ""
    cpu: CpuSpec = field(default_factory=CpuSpec)
    budget: BudgetSpec = field(default_factory=BudgetSpec)
    latency: LatencySpec = field(default_factory=LatencySpec)
    frame: FrameSpec = field(default_factory=FrameSpec)
    accuracy: AccuracySpec = field(default_factory=AccuracySpec)
    measure: MeasureSpec = field(default_factory=MeasureSpec)

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").replace("-", "").isalnum():
            raise ProfileError(f"name must be a non-empty identifier (letters, digits, _ -), got {self.name!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def load_profile(path: str | Path) -> RobotProfile:
    """Read a profile TOML; ConfigError names the key and the file for unknown keys, wrong types, bad values."""
    path = Path(path)
    if not path.exists():
        alt = PROFILE_DIR / f"{path.name}" if path.suffix else PROFILE_DIR / f"{path.name}.toml"
        if alt.exists():
            path = alt
        else:
            known = sorted(p.stem for p in PROFILE_DIR.glob("*.toml"))
            raise ConfigError(f"{path}: no such profile; the profiles shipped with ferry are {known}")
    return load_toml(RobotProfile, path)
