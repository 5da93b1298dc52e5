"""Fixtures for the profile/gate/bundle/ship tests: a tiny FER-like folder and a chain of ONNX artifacts.

Faces are flat gray squares whose brightness encodes the class (plus noise); the "models" are hand-built ONNX graphs
(Conv box blur -> GlobalAveragePool -> Gemm) whose logits are -(x - c_k)^2 up to a constant, i.e. nearest class
centre. The teacher knows the true centres; the student's are shifted, so the two disagree on some faces. The int8
child is the student quantized with onnxruntime's static QDQ quantizer. No torch, so these build in < 1 s.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from ferry_robot import LABELS
from ferry_robot.preprocess import Preprocess
from models.artifact import Artifact

PRE = Preprocess(size=(48, 48), color="gray", interpolation="area", scale=1 / 255, mean=(0.5,), std=(0.25,))
# profile.json of a real run on FER2013 PublicTest (flip TTA, 2 AVX2 cores) cut to three records: the torch teacher
# fer_vgg_w48.fer2013, its pruned int8 ONNX (passes, paired with both references) and a file that is not ONNX
RECORDED_REPORT = Path(__file__).parent / "fixtures" / "profile_report.json"
LEVELS = np.array([30, 62, 94, 126, 158, 190, 222], float)  # class k's mean pixel


def make_fer_dir(root: Path, per_class: int = 12, noise: float = 14.0, seed: int = 0) -> Path:
    """Kaggle layout: root/test/<class>/PublicTest_<i>.png (png: lossless, so every reader sees the same pixels)."""
    rng = np.random.default_rng(seed)
    for k, name in enumerate(LABELS):
        d = root / "test" / name
        d.mkdir(parents=True, exist_ok=True)
        n = per_class if name != "disgust" else max(2, per_class // 3)
        for i in range(n):
            level = LEVELS[k] + rng.normal(0, noise)
            img = np.clip(rng.normal(level, 20, (48, 48)), 0, 255).astype(np.uint8)
            cv2.imwrite(str(d / f"PublicTest_{k}{i:04d}.png"), img)
    return root


def _centres(shift: float) -> np.ndarray:
    # model input x = (p/255 - 0.5)/0.25; the blur+pool keeps the mean
    return ((LEVELS + shift) / 255 - 0.5) / 0.25


def make_onnx(path: Path, shift: float = 0.0, softmax: bool = False) -> Path:
    c = _centres(shift)
    k = len(c)
    w = np.full((k, 1, 3, 3), 1 / 9, np.float32)  # every channel: same box blur
    b = np.zeros(k, np.float32)
    # logits_j = 2 c_j x - c_j^2 from channel j's mean: Gemm with a diagonal matrix
    gw = np.diag(2 * c).astype(np.float32)
    gb = (-(c ** 2)).astype(np.float32)
    nodes = [
        helper.make_node("Conv", ["input", "w", "b"], ["conv"], kernel_shape=[3, 3]),
        helper.make_node("GlobalAveragePool", ["conv"], ["pool"]),
        helper.make_node("Flatten", ["pool"], ["flat"]),
        helper.make_node("Gemm", ["flat", "gw", "gb"], ["logits" if not softmax else "z"]),
    ]
    if softmax:
        nodes.append(helper.make_node("Softmax", ["z"], ["logits"], axis=1))
    graph = helper.make_graph(
        nodes, "fer_fixture",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, ["batch", 1, 48, 48])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["batch", k])],
        [numpy_helper.from_array(w, "w"), numpy_helper.from_array(b, "b"), numpy_helper.from_array(gw, "gw"),
         numpy_helper.from_array(gb, "gb")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="ferry-tests")
    model.ir_version = 9
    onnx.checker.check_model(model)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))
    return path


def quantize(src: Path, dst: Path, fer_dir: Path, reduce_range: bool = True) -> Path:
    """Static QDQ int8. ``reduce_range`` (7-bit weights) avoids the U8S8 int16 saturation of AVX2 without VNNI:
    this fixture's box-blur weights all quantize to 127, and without it the fused QLinearConv saturates."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    imgs = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted((fer_dir / "test").rglob("*.png"))]

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter([{"input": PRE([im])} for im in imgs])

        def get_next(self):
            return next(self.it, None)

    quantize_static(str(src), str(dst), Reader(), quant_format=QuantFormat.QDQ, activation_type=QuantType.QUInt8,
                    weight_type=QuantType.QInt8, per_channel=False, reduce_range=reduce_range)
    return dst


def make_chain(root: Path, fer_dir: Path, student_shift: float = 9.0) -> dict[str, Artifact]:
    """teacher (onnx, exact centres) -> student (stage onnx, shifted) -> int8 (quantized student)."""
    root.mkdir(parents=True, exist_ok=True)
    pre = PRE.to_dict()
    t = Artifact.create(name="fixture_teacher", stage="teacher", path=make_onnx(root / "teacher.onnx", 0.0),
                        config={"labels": list(LABELS)}, preprocessing=pre, metrics={"params": 126})
    t.save()
    s = Artifact.create(name="fixture_student", stage="onnx", path=make_onnx(root / "student.onnx", student_shift),
                        config={"labels": list(LABELS)}, preprocessing=pre, parent=t)
    s.save()
    q = Artifact.create(name="fixture_student_int8", stage="int8",
                        path=quantize(s.path, root / "student_int8.onnx", fer_dir),
                        config={"labels": list(LABELS)}, preprocessing=pre, parent=s)
    q.save()
    return {"teacher": t, "student": s, "int8": q}


# ---------------------------------------------------------------------------------------------------------- pytest
import pytest  # noqa: E402

FAST_PROFILE = """
name = "fast"
description = "test profile: the Tiago++ limits, few timing runs"
[cpu]
cores = 2
model = "test"
isa_required = []
isa_absent = []
[budget]
model_file_mb = 150.0
detector_files_mb = 0.93
ram_mb = 512.0
[latency]
face_p95_ms = 50.0
faces_per_frame = 4
frame_p95_ms = 200.0
[frame]
rate_hz = 0.2  # 5 s: a budget no loaded CI host misses (this is not a timing test)
faces = 4
detector = "yunet"
frames = 20
[accuracy]
ci_level = 98
floor = {floor}
max_drop_vs_teacher = {drop}
max_drop_vs_parent = {drop}
recall_floor = 0.0
[measure]
warmup = 3
runs = 40
runs_frame = 40
min_runs = 40
max_seconds = 5.0
"""


def write_profile(path: Path, floor: float = 0.45, drop: float = 0.35) -> Path:
    path.write_text(FAST_PROFILE.format(floor=floor, drop=drop))
    return path


# Session fixtures imported by several test modules: pytest would build them once per importing module, so each
# memoises its result here (one build per session; the tmp_path_factory folders live for the whole session).
_MEMO: dict[str, object] = {}


@pytest.fixture(scope="session")
def fer_dir(tmp_path_factory) -> Path:
    if "fer_dir" not in _MEMO:
        _MEMO["fer_dir"] = make_fer_dir(tmp_path_factory.mktemp("fer"))
    return _MEMO["fer_dir"]


@pytest.fixture(scope="session")
def chain(tmp_path_factory, fer_dir) -> dict[str, Artifact]:
    if "chain" not in _MEMO:
        _MEMO["chain"] = make_chain(tmp_path_factory.mktemp("artifacts"), fer_dir)
    return _MEMO["chain"]


@pytest.fixture(scope="session")
def profiled(tmp_path_factory, fer_dir, chain) -> dict:
    """profiles.run over the fixture chain with a fast profile: (exit code, report dict, out dir, profile path)."""
    if "profiled" in _MEMO:
        return _MEMO["profiled"]
    import json

    from profiles import run

    out = tmp_path_factory.mktemp("report")
    prof = write_profile(out / "fast.toml")
    root = chain["teacher"].path.parent
    rc = run.main([str(chain["int8"].path), "--profile", str(prof), "--data", str(fer_dir), "--search", str(root),
                   "--out", str(out)])
    _MEMO["profiled"] = {"rc": rc, "report": json.loads((out / "profile.json").read_text()), "out": out,
                         "profile": prof}
    return _MEMO["profiled"]
