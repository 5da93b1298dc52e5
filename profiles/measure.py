"""Measurements of one artifact against a robot profile, each in a fresh subprocess pinned to the profile's cores.

``measure_latency(art, profile, data_dir, work_dir, tta)`` then ``add_accuracy(rec, ...)`` make one
:class:`models.measurement.Measurement` (``profiles.run`` times every artifact before it scores any): file size,
params/MACs, latency at batch 1 and batch N (median/p95/p99 after warm-up, with the host's CPU model, ISA flags and
load beside it), peak RSS, and accuracy on the test split (Wilson + normal CIs at z95/z98, macro-F1, per-class
recall with CIs, confusion matrix). Per-item predictions are saved beside (``work_dir/<sha>.preds.npz``, keyed by image key) so
:func:`paired` can compare two artifacts item by item (McNemar + CI of the paired difference).

Why subprocesses: a fresh interpreter per measurement means no warm caches, allocator state or thread pools from
an earlier model; ``os.sched_setaffinity`` pins it to the profile's cores before onnxruntime starts its threads, and
``intra_op_num_threads`` = cores. The latency worker imports only what the robot runs (numpy, cv2, onnxruntime,
the preprocessing contract), so its peak RSS is the robot process's, not this pipeline's.

Worker entry point (internal): ``python -m profiles.measure --worker {latency,accuracy} SPEC.json OUT.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from ferry import hostinfo
from ferry.config import setup_logging
from models.measurement import Accuracy, Latency, Measurement, MeasurementError, ModelIO, Size

log = logging.getLogger(__name__)
R = TypeVar("R", Accuracy, Latency)

ONNX_SUFFIXES = (".onnx",)
TORCH_SUFFIXES = (".safetensors", ".pt", ".pth")
_REPO = Path(__file__).resolve().parents[1]


class MeasureError(RuntimeError):
    """A measurement subprocess failed (names the artifact, the measurement and the subprocess's stderr tail)."""


# ---------------------------------------------------------------------------------------------------------- host
def host_info(cores: int | None = None) -> dict[str, Any]:
    """CPU model, ISA flags (``ferry.hostinfo.ISA_FLAGS``), cores, affinity and load of this host.

    Read from /proc/cpuinfo (not ``hostinfo.hardware``, which imports torch: the latency worker must not).
    """
    model, flags = hostinfo.cpu_model_and_flags()
    try:
        affinity = sorted(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        affinity = list(range(os.cpu_count() or 1))
    import platform

    out = {"cpu": model, "cpu_id": hostinfo.cpu_id(), "isa": hostinfo.isa(flags), "machine": platform.machine(),
           "cpu_count": os.cpu_count(), "affinity": affinity, "loadavg_1m": round(os.getloadavg()[0], 2)}
    if cores is not None:
        out["cores_requested"] = cores
    return out


def pin_cores(cores: int) -> list[int]:
    """Pin this process to the first ``cores`` CPUs it may run on; returns the CPUs actually used."""
    allowed = sorted(os.sched_getaffinity(0))
    use = allowed[:cores]
    os.sched_setaffinity(0, use)
    return use


def _rss_mb(field: str = "VmRSS") -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024 / 1e6  # kB -> MB
    return float("nan")


# ---------------------------------------------------------------------------------------------------------- static
def kind_of(path: Path) -> str:
    if path.suffix in ONNX_SUFFIXES:
        return "onnx"
    if path.suffix in TORCH_SUFFIXES:
        return "torch"
    raise MeasureError(f"{path}: cannot measure a {path.suffix!r} file; expected .onnx or a torch checkpoint")


def file_size(path: Path) -> Size:
    """Bytes of the model and of any ONNX external-data files it references; MB = 10^6 B, MiB = 2^20 B."""
    files = [path]
    if path.suffix == ".onnx":
        import onnx

        m = onnx.load(str(path), load_external_data=False)
        ext = set()
        for t in m.graph.initializer:
            if t.data_location == onnx.TensorProto.EXTERNAL:
                ext.update(e.value for e in t.external_data if e.key == "location")
        files += [path.parent / e for e in sorted(ext)]
    total = sum(f.stat().st_size for f in files)
    return Size(bytes=total, mb=total / 1e6, mib=total / 2**20, files=[f.name for f in files])


def onnx_counts(path: Path) -> dict[str, int]:
    """Parameters and multiply-accumulates (batch 1) counted from an ONNX graph.

    Params: elements of the weight/bias initializers, excluding quantization scales and zero points and int64
    shape constants. MACs: Conv/ConvInteger/QLinearConv, Gemm/MatMul(+Integer, QLinear) from inferred shapes.
    """
    import onnx
    from onnx import shape_inference

    m = onnx.load(str(path), load_external_data=False)
    try:
        m = shape_inference.infer_shapes(m)
    except Exception as e:  # shape inference is best effort
        log.warning("measure: shape inference failed for %s (%s); MACs will be partial", path.name, e)
    g = m.graph
    inits = {t.name: t for t in g.initializer}
    qparam_idx = {"QuantizeLinear": (1, 2), "DequantizeLinear": (1, 2), "QLinearConv": (1, 2, 4, 5, 6, 7),
                  "QLinearMatMul": (1, 2, 4, 5, 6, 7), "ConvInteger": (2, 3), "MatMulInteger": (2, 3),
                  "QLinearAdd": (1, 2, 4, 5, 6, 7), "QLinearGlobalAveragePool": (1, 2, 3, 4)}
    excluded = set()
    for node in g.node:
        for i in qparam_idx.get(node.op_type, ()):
            if i < len(node.input):
                excluded.add(node.input[i])
    params = 0
    for name, t in inits.items():
        if name in excluded or t.data_type in (onnx.TensorProto.INT64, onnx.TensorProto.INT32):
            continue
        n = int(np.prod(t.dims)) if len(t.dims) else 1
        if n > 1:
            params += n

    shapes: dict[str, list[int]] = {}
    for vi in list(g.value_info) + list(g.input) + list(g.output):
        dims = vi.type.tensor_type.shape.dim
        shapes[vi.name] = [d.dim_value if d.HasField("dim_value") else 1 for d in dims]  # symbolic (batch) -> 1
    for name, t in inits.items():
        shapes[name] = list(t.dims)

    def shp(name: str) -> list[int] | None:
        return shapes.get(name)

    macs = 0
    for node in g.node:
        op = node.op_type
        if op in ("Conv", "ConvInteger", "QLinearConv"):
            w_i, y = (3 if op == "QLinearConv" else 1), node.output[0]
            w, out = shp(node.input[w_i]), shp(y)
            if w and out and len(out) >= 3:
                macs += int(np.prod(out[1:])) * int(np.prod(w[1:]))
        elif op in ("Gemm", "MatMul", "MatMulInteger", "QLinearMatMul"):
            a = shp(node.input[0])
            out = shp(node.output[0])
            if a and out:
                k = a[-1]
                if op == "Gemm":
                    trans_a = next((at.i for at in node.attribute if at.name == "transA"), 0)
                    k = a[0] if trans_a else a[-1]
                macs += int(np.prod(out)) * int(k)
    return {"params": int(params), "macs": int(macs)}


def onnx_io(path: Path) -> ModelIO:
    """Input/output names and the output kind (probabilities when the graph ends in Softmax, else logits)."""
    import onnx

    m = onnx.load(str(path), load_external_data=False)
    g = m.graph
    init = {t.name for t in g.initializer}
    inputs = [i.name for i in g.input if i.name not in init]
    outputs = [o.name for o in g.output]
    producer = {o: n for n in g.node for o in n.output}
    last = producer.get(outputs[0]) if outputs else None
    kind = "probabilities" if last is not None and last.op_type in ("Softmax", "LogSoftmax") else "logits"
    if last is not None and last.op_type == "LogSoftmax":
        kind = "logits"  # log-probabilities are logits up to a constant; argmax is the same
    return ModelIO(input=inputs[0] if inputs else None, inputs=inputs, output=outputs[0] if outputs else None,
                   outputs=outputs, output_kind=kind,
                   opset=[{"domain": o.domain, "version": o.version} for o in m.opset_import])


# ---------------------------------------------------------------------------------------------------------- workers
def _timed(fn, warmup: int, runs: int, max_seconds: float, min_runs: int, desc: str) -> np.ndarray:
    from tqdm import tqdm

    for _ in range(warmup):
        fn()
    out = []
    deadline = time.perf_counter() + max_seconds
    for i in tqdm(range(runs), desc=desc, unit="run", leave=False, file=sys.stderr, mininterval=1.0):
        t0 = time.perf_counter_ns()
        fn()
        out.append((time.perf_counter_ns() - t0) / 1e6)
        if i + 1 >= min_runs and time.perf_counter() > deadline:
            break
    return np.asarray(out)


class _TopUp:
    """The profile's face detector on a composed frame, topped up to ``n`` faces with the pasted boxes it missed, so
    every timed frame classifies exactly ``n`` faces (the detector's own time and count are what they are)."""

    def __init__(self, det: Any, n: int):
        self.det, self.n, self.truth, self.found = det, n, [], []
        self.name = det.name

    def reset(self) -> None:
        self.det.reset()

    def faces(self, frame: np.ndarray) -> list:
        return self.det.faces(frame)

    def __call__(self, frame: np.ndarray) -> list:
        from ferry_robot.detect import Detection, iou

        got = list(self.det(frame))[:self.n]
        self.found.append(len(got))
        for box in self.truth:
            if len(got) >= self.n:
                break
            if all(iou(box, d.box) < 0.3 for d in got):
                got.append(Detection(tuple(int(v) for v in box)))
        return got


def _frame_series(clf: Any, pre: Any, spec: dict[str, Any]) -> dict[str, Any]:
    """The runtime's whole frame (``ferry_robot.pipeline.Pipeline``: detect, crop, classify N faces, track, draw)
    on 640x480-like frames composed from FER2013 test faces (noise crops without data), timed per stage."""
    import cv2

    from ferry_robot.compose import compose_frame, load_faces
    from ferry_robot.detect import DetectConfig, make_detector
    from ferry_robot.pipeline import Pipeline
    from ferry_robot.track import Tracker

    f, cores, n = spec["frame"], spec["cores"], spec["frame"]["faces"]
    cv2.setNumThreads(cores)
    (w, h), rng = f["size"], np.random.RandomState(0)
    faces = [c for c, _, _ in load_faces(spec["data"], "test", per_class=10)] if spec.get("data") else []
    source = "FER2013 test faces" if len(faces) >= n else "noise crops (no test faces given)"
    if len(faces) < n:
        faces = [rng.randint(0, 256, (48, 48)).astype(np.uint8) for _ in range(max(16, n))]
    side = int(min(140, 0.7 * min(w, h) / np.ceil(np.sqrt(n))))
    scenes = []
    for _ in range(6):  # 6 scenes, 10 frames each in turn (a tracker sees a stream, not one still)
        idx = rng.choice(len(faces), n, replace=False)
        scenes.append(compose_frame([faces[j] for j in idx], rng, size=(h, w), side=(max(40, side - 40), side)))
    det = _TopUp(make_detector(DetectConfig(detector=f["detector"], detect_width=f["detect_width"])), n)
    pipe = Pipeline(clf, pre, det, tracker=Tracker())
    pipe.warmup((h, w, 3))
    stages: dict[str, list[float]] = {k: [] for k in ("total", "detect", "preprocess", "classify", "render")}
    warm = max(1, spec["measure"]["warmup"] // 5)
    for i in range(warm + f["frames"]):
        frame, det.truth = scenes[(i // 10) % len(scenes)]
        res = pipe.process(frame, render=True)
        if i >= warm:
            for k in stages:
                stages[k].append(res.timings_ms[k])
    found = det.found[-f["frames"]:]
    return {"samples_ms": stages, "faces": n, "detector": det.name, "detect_width": f["detect_width"],
            "size": [w, h], "faces_source": source, "detected_mean": float(np.mean(found)),
            "rate_hz": f["rate_hz"], "opencv": cv2.__version__, "opencv_threads": cv2.getNumThreads()}


def _latency_worker(spec: dict[str, Any]) -> dict[str, Any]:
    """Robot-like process: load the model, time batch 1 and batch N end to end (preprocess + run), and — ONNX, with
    a ``frame`` spec — the runtime's whole frame (detector + N faces + tracking + overlay)."""
    from ferry_robot.preprocess import Preprocess

    cores = spec["cores"]
    threads, spin = int(spec.get("threads") or cores), spec.get("spin")
    pre = Preprocess.from_dict(spec["preprocessing"])
    rng = np.random.default_rng(0)
    side = spec["crop_size"]
    crops = [rng.integers(0, 256, (side, side), dtype=np.uint8) for _ in range(spec["faces_per_frame"])]
    mode = spec.get("tta", "none")
    clf = None
    if spec["kind"] == "onnx":
        import onnxruntime as ort

        from ferry_robot.classifier import Classifier

        rss_base = _rss_mb()
        t0 = time.perf_counter()
        clf = Classifier(spec["path"], spec["labels"], spec.get("output_kind", "logits"), threads=threads,
                         preprocess=pre, tta=mode, **({} if spin is None else {"spin": spin}))
        load_s = time.perf_counter() - t0

        def run(batch):  # the robot's classifier: resize, TTA views, one session call, merge, softmax
            return clf.classify(np.stack([pre.resize(c) for c in batch]))

        runtime = {"onnxruntime": ort.__version__, "intra_op_num_threads": threads,
                   "providers": clf.session.get_providers(), "spin": clf.spin}
    else:
        import torch

        torch.set_num_threads(cores)
        rss_base = _rss_mb()
        from models.predict import load_predictor, predict

        t0 = time.perf_counter()
        p = load_predictor(spec["path"], threads=cores)
        load_s = time.perf_counter() - t0

        def run(batch):
            return predict(p, batch, mode)

        runtime = {"torch": torch.__version__, "torch_threads": torch.get_num_threads()}
    m = spec["measure"]
    one = _timed(lambda: run(crops[:1]), m["warmup"], m["runs"], m["max_seconds"], m["min_runs"], "latency b1")
    n = len(crops)
    frame = _timed(lambda: run(crops), max(1, m["warmup"] // 2), m["runs_frame"], m["max_seconds"], m["min_runs"],
                   f"latency b{n}")
    x1 = pre(crops[:1])
    only = None
    if clf is not None:
        only = _timed(lambda: clf.session.run(None, {clf.input_name: x1}), 10, m["min_runs"], m["max_seconds"],
                      m["min_runs"], "model only")
    rss_classifier = _rss_mb("VmHWM")
    pipeline = _frame_series(clf, pre, spec) if clf is not None and spec.get("frame") else None
    # Raw timings only: summarising here would import scipy and inflate the peak RSS we report.
    return {
        "samples_face_ms": one.tolist(), "samples_frame_ms": frame.tolist(),
        "samples_model_only_ms": None if only is None else only.tolist(), "faces": n, "load_s": load_s,
        "runtime": runtime, "rss_baseline_mb": rss_base, "rss_classifier_mb": rss_classifier,
        "rss_peak_mb": _rss_mb("VmHWM"), "crop": [side, side], "pipeline": pipeline,
    }


def _accuracy_worker(spec: dict[str, Any]) -> dict[str, Any]:
    """Predict every test image; writes per-item predictions (keys, labels, scores) to spec['preds']."""
    from ferry.data import load_folder
    from ferry.splits import pick_test_split
    from ferry.stats import Z95, Z98, classification_summary, per_class_recall_ci, wilson_ci
    from ferry_robot import LABELS
    from ferry_robot.preprocess import Preprocess
    from models.predict import OnnxPredictor, load_predictor, predict

    data = pick_test_split(load_folder(spec["data"], subdirs=("test",), progress=False), "public")
    cores = spec["cores"]
    if spec["kind"] == "onnx":
        pred = OnnxPredictor(Path(spec["path"]), Preprocess.from_dict(spec["preprocessing"]), spec["labels"], cores,
                             spec["output_kind"])
    else:
        import torch

        torch.set_num_threads(cores)
        pred = load_predictor(spec["path"], threads=cores)
    if tuple(pred.labels) != tuple(LABELS):
        raise MeasureError(f"{spec['path']}: label order {pred.labels} differs from FER2013's {LABELS}")
    from tqdm import tqdm

    t0 = time.perf_counter()
    chunks = []
    for i in tqdm(range(0, len(data), 256), desc="accuracy", unit="batch", leave=False, file=sys.stderr):
        chunks.append(predict(pred, data.images[i:i + 256], spec.get("tta", "none")))
    scores = np.concatenate(chunks).astype(np.float32)
    wall = time.perf_counter() - t0
    y_pred = scores.argmax(1)
    out = classification_summary(data.labels, y_pred, LABELS)
    cm = np.asarray(out["confusion"])
    out["per_class"] = {name: {**r, "ci95_low": wilson_ci(r["correct"], r["n"], Z95)[0],
                               "ci95_high": wilson_ci(r["correct"], r["n"], Z95)[1]}
                        for name, r in zip(LABELS, per_class_recall_ci(cm, Z98))}
    out["data"] = str(spec["data"])
    out["data_hash"] = data.content_hash
    out["split"] = "PublicTest (DATA/test/ images with that prefix, or none: ferry.splits.pick_test_split)"
    out["wall_s"] = wall
    out["scores_are"] = spec.get("output_kind", "logits")
    out["tta"] = spec.get("tta", "none")
    if spec["kind"] == "onnx" and spec.get("output_kind") == "logits":
        # A graph without a final Softmax whose rows all sum to 1 would be mislabelled: say so.
        sums = scores.sum(1)
        out["rows_sum_to_one"] = bool(np.allclose(sums, 1, atol=1e-3) and (scores >= 0).all())
    np.savez(spec["preds"], keys=data.keys, y_true=data.labels, y_pred=y_pred, scores=scores)
    return out


def _worker_main(kind: str, spec_path: str, out_path: str) -> int:
    spec = json.loads(Path(spec_path).read_text())
    used = pin_cores(spec["cores"])  # before onnxruntime/torch start their thread pools
    os.environ["OMP_NUM_THREADS"] = str(spec["cores"])
    clock = hostinfo.CpuClock(used)
    result = (_latency_worker if kind == "latency" else _accuracy_worker)(spec)
    others = clock.others()
    result["host"] = {**host_info(spec["cores"]), "pinned": used,
                      **({} if others is None else {"other_cpus": round(others, 2)})}
    Path(out_path).write_text(json.dumps(result))
    return 0


# ---------------------------------------------------------------------------------------------------------- driver
def _run_worker(kind: str, spec: dict[str, Any], work_dir: Path, tag: str, timeout: float) -> dict[str, Any]:
    work_dir.mkdir(parents=True, exist_ok=True)
    spec_path, out_path = work_dir / f"{tag}.{kind}.spec.json", work_dir / f"{tag}.{kind}.json"
    spec_path.write_text(json.dumps(spec))
    out_path.unlink(missing_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": str(spec["cores"]), "PYTHONPATH": str(_REPO) + os.pathsep +
           os.environ.get("PYTHONPATH", "")}
    cmd = [sys.executable, "-m", "profiles.measure", "--worker", kind, str(spec_path), str(out_path)]
    try:
        proc = subprocess.run(cmd, cwd=_REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired as e:
        raise MeasureError(f"{spec['path']}: {kind} measurement ran past {timeout:.0f} s; raise measure.max_seconds "
                           f"or check the host's load") from e
    if proc.returncode != 0 or not out_path.exists():
        tail = "\n".join(proc.stderr.strip().splitlines()[-15:])
        raise MeasureError(f"{spec['path']}: {kind} measurement failed (exit {proc.returncode}):\n{tail}")
    return json.loads(out_path.read_text())


def _tag(art, tta: str) -> str:
    return f"{art.name}-{art.sha256[:12]}".replace("/", "_") + ("" if tta == "none" else f"-tta_{tta}")


def _timeout(profile) -> float:
    return 4 * profile.measure.max_seconds + 600


def measure_latency(art, profile, data_dir: str | Path | None, work_dir: str | Path,
                    tta: str = "none", *, threads: int | None = None, spin: str | None = None) -> Measurement:
    """The machine's figures of one artifact (size, counts, latency, whole frame, RSS) under ``tta``, without
    accuracy: :func:`add_accuracy` completes the record. ``data_dir`` only supplies the whole frame's faces.
    ``threads`` (ONNX Runtime's intra-op threads; None = the profile's cores) and ``spin`` (what its idle workers
    do, ``ferry_robot.classifier.SPIN_OPTIONS``; None = the classifier's default) are the classifier's session
    options (``benchmarks/bench_ort_threads.py`` compares them); the process is pinned to the profile's cores.

    ``profiles.run`` times every artifact before it scores any, so no timing follows minutes of full-load scoring
    (a torch teacher's) in the same run. Competing load during a timing is measured, not inferred: the worker
    records the pinned cores' busy time spent by other processes (``latency.host.other_cpus``)."""
    (out,) = measure_interleaved([(art, tta)], profile, data_dir, work_dir, 1, threads=threads, spin=spin)
    if isinstance(out, MeasureError):
        raise out
    return out


def measure_interleaved(jobs: list[tuple[Any, str]], profile, data_dir: str | Path | None, work_dir: str | Path,
                        rounds: int, *, threads: int | None = None, spin: str | None = None,
                        progress: bool = False) -> list[Measurement | MeasureError]:
    """:func:`measure_latency` of every (artifact, TTA mode) in ``jobs``, timed in ``rounds`` interleaved rounds:
    each round runs every job once in turn, in a fresh pinned worker, with 1/``rounds`` of the profile's runs,
    frames and seconds, and each job's samples are pooled over the rounds. Host drift (a neighbour's load, clock
    changes) then falls on every job alike instead of on whichever ran in the bad minute, so the artifacts' figures
    can be compared with each other; each record keeps its per-round face medians (``latency.round_face_median_ms``)
    so the drift itself is visible. One result per job, in order: its Measurement, or the MeasureError of the first
    round that failed (a failed job is not timed again)."""
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    prepared: list[dict[str, Any] | MeasureError] = []
    for art, tta in jobs:
        try:
            prepared.append(_prepare_latency(art, profile, data_dir, tta, threads, spin, rounds))
        except MeasureError as e:
            prepared.append(e)
    raws: list[list[dict[str, Any]]] = [[] for _ in jobs]
    t0 = time.perf_counter()
    order = [(i, j) for i in range(rounds) for j in range(len(jobs))]
    if progress:
        from tqdm import tqdm

        order = tqdm(order, desc=f"profile: latency ({rounds} rounds)" if rounds > 1 else "profile: latency",
                     unit="run", file=sys.stderr)
    walls = [0.0] * len(jobs)
    for i, j in order:
        job = prepared[j]
        if isinstance(job, MeasureError):
            continue
        t = time.perf_counter()
        try:
            raws[j].append(_run_worker("latency", job["spec"], work_dir,
                                       job["tag"] + ("" if rounds == 1 else f".r{i}"), _timeout(profile)))
        except MeasureError as e:
            prepared[j] = e
        walls[j] += time.perf_counter() - t
    out: list[Measurement | MeasureError] = []
    for j, (art, tta) in enumerate(jobs):
        job = prepared[j]
        if isinstance(job, MeasureError):
            out.append(job)
            continue
        raw = _pool_rounds(raws[j]) if rounds > 1 else raws[j][0]
        try:
            lat = _summarise_latency(raw, work_dir / f"{job['tag']}.timings.npz", f"{art.path}: latency worker")
        except MeasureError as e:
            out.append(e)
            continue
        out.append(Measurement(name=art.name, stage=art.stage, kind=job["kind"], path=str(art.path), tta=tta,
                               sha256=art.sha256, parent_sha256=art.parent_sha256, lineage=art.lineage,
                               preprocessing=art.preprocessing, size=job["size"], io=job["io"],
                               params=job["counts"].get("params"), macs=job["counts"].get("macs"),
                               counts_source=job["source"] if job["counts"] else None, labels=job["labels"],
                               latency=lat, rss_peak_mb=lat.rss_peak_mb, measure_wall_s=walls[j]))
    log.debug("measure: %d latency job(s) x %d round(s) in %.0f s", len(jobs), rounds, time.perf_counter() - t0)
    return out


def _prepare_latency(art, profile, data_dir, tta: str, threads: int | None, spin: str | None,
                     rounds: int) -> dict[str, Any]:
    """One job's static figures (size, counts, I/O) and its worker spec, with 1/``rounds`` of the timed work."""
    path = Path(art.path)
    kind = kind_of(path)
    counts = {k: int(art.metrics[k]) for k in ("params", "macs") if isinstance(art.metrics.get(k), (int, float))}
    source = "record"
    io = None
    try:
        size = file_size(path)
        if kind == "onnx":
            io = onnx_io(path)
            if len(counts) < 2:
                counts = {**onnx_counts(path), **counts}
                source = "onnx graph" if not counts.keys() & art.metrics.keys() else "record + onnx graph"
    except Exception as e:  # protobuf/onnx raise their own types for a corrupt file
        raise MeasureError(f"{path}: cannot read the model ({type(e).__name__}: {e})") from e
    m, fs = profile.measure, profile.frame

    def share(n: int) -> int:  # this round's part of a count (the pooled series keeps at least the whole)
        return -(-n // rounds)

    frame_spec = {"rate_hz": fs.rate_hz, "faces": fs.faces, "detector": fs.detector, "detect_width": fs.detect_width,
                  "size": list(fs.size), "frames": share(fs.frames)} if fs.rate_hz else None
    spec = {"path": str(path), "kind": kind, "cores": profile.cpu.cores, "preprocessing": art.preprocessing,
            "tta": tta, **({} if threads is None else {"threads": int(threads)}),
            **({} if spin is None else {"spin": spin}),
            "crop_size": m.crop_size,
            "measure": {"warmup": m.warmup, "runs": share(m.runs), "runs_frame": share(m.runs_frame),
                        "max_seconds": m.max_seconds / rounds, "min_runs": share(m.min_runs)},
            "faces_per_frame": profile.latency.faces_per_frame, "labels": list(art.labels),
            "output_kind": io.output_kind if io is not None else "logits", "frame": frame_spec,
            "data": None if data_dir is None else str(data_dir)}
    return {"spec": spec, "tag": _tag(art, tta), "kind": kind, "size": size, "io": io, "counts": counts,
            "source": source, "labels": list(art.labels)}


def _pool_rounds(raws: list[dict[str, Any]]) -> dict[str, Any]:
    """One worker output from several rounds' outputs: the timings concatenated, peak memory and competing load
    the worst round's, load time the median; ``rounds`` and each round's face median say how far the host drifted."""
    first = raws[0]
    out = {**first, "samples_face_ms": [x for r in raws for x in r["samples_face_ms"]],
           "samples_frame_ms": [x for r in raws for x in r["samples_frame_ms"]],
           "samples_model_only_ms": None if first["samples_model_only_ms"] is None
           else [x for r in raws for x in r["samples_model_only_ms"]],
           "load_s": float(np.median([r["load_s"] for r in raws])),
           **{k: max(r[k] for r in raws) for k in ("rss_baseline_mb", "rss_classifier_mb", "rss_peak_mb")},
           "rounds": len(raws), "round_face_median_ms": [float(np.median(r["samples_face_ms"])) for r in raws],
           "round_runs": {k: [len(r[f"samples_{k}_ms"]) for r in raws] for k in ("face", "frame", "model_only")
                          if first[f"samples_{k}_ms"] is not None}}
    worst = max(raws, key=lambda r: (r["host"].get("other_cpus") or 0.0, r["host"]["loadavg_1m"]))
    out["host"] = {**first["host"], **{k: worst["host"][k] for k in ("other_cpus", "loadavg_1m") if k in worst["host"]}}
    if first.get("pipeline"):
        pls = [r["pipeline"] for r in raws]
        out["pipeline"] = {**pls[0], "samples_ms": {k: [x for p in pls for x in p["samples_ms"][k]]
                                                    for k in pls[0]["samples_ms"]},
                           "round_runs": {k: [len(p["samples_ms"][k]) for p in pls] for k in pls[0]["samples_ms"]},
                           "detected_mean": float(np.mean([p["detected_mean"] for p in pls]))}
    return out


def add_accuracy(rec: Measurement, art, profile, data_dir: str | Path, work_dir: str | Path) -> Measurement:
    """``rec`` (from :func:`measure_latency`) with the accuracy on ``data_dir``'s test split under ``rec.tta`` and
    its per-item predictions (``work_dir/<tag>.preds.npz``) for the paired comparisons."""
    work_dir = Path(work_dir)
    tag = _tag(art, rec.tta)
    t0 = time.perf_counter()
    preds = work_dir / f"{tag}.preds.npz"
    spec = {"path": rec.path, "kind": rec.kind, "cores": profile.cpu.cores, "preprocessing": art.preprocessing,
            "tta": rec.tta, "data": str(data_dir), "labels": list(rec.labels),
            "output_kind": rec.io.output_kind if rec.io is not None else "logits", "preds": str(preds)}
    acc = _parse(Accuracy, _run_worker("accuracy", spec, work_dir, tag, _timeout(profile)),
                 f"{rec.path}: accuracy worker")
    return replace(rec, accuracy=acc, preds=str(preds),
                   measure_wall_s=(rec.measure_wall_s or 0.0) + time.perf_counter() - t0)


def log_measurement(rec: Measurement) -> None:
    lat, acc, pl = rec.latency, rec.accuracy, rec.latency.pipeline
    log.info("measure: %s (%s%s): %.2f MB, face p95 %.2f ms, frame(%d) p95 %.2f ms%s, RSS %.0f MB%s [%s, %s]",
             rec.name, rec.stage, "" if rec.tta == "none" else f", tta {rec.tta}", rec.size.mb, lat.face.p95_ms,
             lat.frame.faces, lat.frame.p95_ms,
             f", whole frame ({pl.detector}, {pl.faces} faces) p95 {pl.total.p95_ms:.2f} ms" if pl else "",
             lat.rss_peak_mb, f", acc {acc.accuracy:.4f} [98% {acc.ci98_low:.4f}, {acc.ci98_high:.4f}] n={acc.n}"
             if acc else "", lat.host.cpu, ",".join(lat.host.isa))


def _parse(cls: type[R], d: dict[str, Any], where: str) -> R:
    """A worker's output as its typed record; one that does not fit the schema is a MeasureError."""
    try:
        return cls.from_dict(d, where)
    except MeasurementError as e:
        raise MeasureError(str(e)) from e


def _summarise_latency(raw: dict[str, Any], timings_path: Path, where: str) -> Latency:
    from ferry.stats import latency_summary

    face = np.asarray(raw.pop("samples_face_ms"))
    frame = np.asarray(raw.pop("samples_frame_ms"))
    only = raw.pop("samples_model_only_ms")
    pl = raw.get("pipeline")
    stages = {k: np.asarray(v) for k, v in pl.pop("samples_ms").items()} if pl else {}
    runs = raw.pop("round_runs", {})  # interleaved rounds: each series' run count per round, for the round CI
    stage_runs = pl.pop("round_runs", {}) if pl else {}
    np.savez(timings_path, face=face, frame=frame, model_only=np.asarray(only if only is not None else []),
             **{f"pipeline_{k}": v for k, v in stages.items()})
    raw["face"] = latency_summary(face, runs.get("face"))
    raw["frame"] = {**latency_summary(frame, runs.get("frame")), "faces": raw.pop("faces")}
    raw["face_model_only"] = latency_summary(np.asarray(only), runs.get("model_only")) if only is not None else None
    if pl:
        raw["pipeline"] = {**{k: latency_summary(v, stage_runs.get(k)) for k, v in stages.items()}, **pl}
    raw["timings"] = str(timings_path)
    return _parse(Latency, raw, where)


def failed_record(art, error: str, tta: str = "none") -> Measurement:
    """The record of an artifact whose measurement under ``tta`` failed: it fails the gate with the error as a
    violation."""
    path = Path(art.path)
    try:
        size = file_size(path)
    except Exception:  # an unreadable file: the error already says why
        size = Size(bytes=path.stat().st_size if path.exists() else 0, mb=float("nan"), mib=float("nan"),
                    files=[path.name])
    return Measurement(name=art.name, stage=art.stage, kind=path.suffix.lstrip("."), path=str(path),
                       sha256=art.sha256, parent_sha256=art.parent_sha256, lineage=art.lineage,
                       preprocessing=art.preprocessing, size=size, params=art.metrics.get("params"),
                       macs=art.metrics.get("macs"), rss_peak_mb=None, error=error, tta=tta)


def load_preds(path: str | Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def paired(reference_preds: str | Path, candidate_preds: str | Path) -> dict[str, Any]:
    """McNemar (exact) and the paired-difference CI of candidate vs reference, items matched by image key."""
    from ferry.stats import paired_test

    a, b = load_preds(reference_preds), load_preds(candidate_preds)
    ia = {k: i for i, k in enumerate(a["keys"].tolist())}
    ib = {k: i for i, k in enumerate(b["keys"].tolist())}
    common = sorted(ia.keys() & ib.keys())
    if not common:
        raise MeasureError(f"{reference_preds} and {candidate_preds} share no image keys; were they measured on "
                           f"the same test split?")
    xa = np.array([ia[k] for k in common])
    xb = np.array([ib[k] for k in common])
    if not np.array_equal(a["y_true"][xa], b["y_true"][xb]):
        raise MeasureError("the same image keys carry different labels in the two prediction files")
    ca = a["y_pred"][xa] == a["y_true"][xa]
    cb = b["y_pred"][xb] == b["y_true"][xb]
    out = paired_test(ca, cb).to_dict()
    out["unmatched"] = len(ia) + len(ib) - 2 * len(common)
    out["agreement"] = float(np.mean(a["y_pred"][xa] == b["y_pred"][xb]))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ferry-measure", description="internal: one measurement in a subprocess")
    ap.add_argument("--worker", choices=("latency", "accuracy"), required=True)
    ap.add_argument("spec")
    ap.add_argument("out")
    args = ap.parse_args(argv)
    setup_logging(logging.WARNING)
    return _worker_main(args.worker, args.spec, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
