"""Quantize stage: ONNX fp32 → int8 with ONNX Runtime static quantization, calibrated on real training faces.

``python -m export.quantize --src artifacts/onnx/x.onnx --out artifacts/int8 [--set calibration=\"entropy\"]``

Steps: ``quant_pre_process`` (shape inference + ORT's basic graph optimisations: Conv-BN folding), then QDQ static
quantization with per-channel int8 weights, calibrated (MinMax, Entropy or Percentile) on ``calib_n`` training
faces through the preprocessing contract (by default from the training slice the pipeline's stages train on:
``calib_split = "train"`` under ``calib_data``; ``"Training"``: the whole split), so this CLI over a pipeline's
ONNX artifact, with the pipeline's data config, reproduces the pipeline's int8 bytes. Activations are uint8 on x86
(U8S8); ``reduce_range`` (7-bit weights) is set when the target ISA has no VNNI, because U8S8 ``vpmaddubsw``
saturates its int16 sums there (ORT's documentation). With ``fallback_k > 0`` the per-node sensitivity is
measured with ORT's ``qdq_loss_debug`` (SQNR of every activation, float model vs QDQ model) and the ``k`` nodes that
lose the most SQNR stay float.

The record says whether int8 is actually faster than its own fp32 on this machine (median latency, 2 threads,
batch 1) and how often it agrees with it on held-out training faces; a slower int8 is logged as a warning and
recorded, never hidden. Agreement below ``min_agreement`` is a :class:`QuantizationError`.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnxruntime.quantization import CalibrationDataReader

from export.onnx_export import (INPUT_NAME, OUTPUT_NAME, FaceError, read_metadata, save_onnx,
                                set_metadata, tensor_bytes)
from ferry import config as cfgio
from ferry import hostinfo
from ferry.ort import session
from ferry.data import load, resolve_data_dir
from ferry.splits import DataConfig, draw_faces, prepare_source
from ferry_robot.preprocess import Preprocess
from models.artifact import Artifact
from models.predict import OnnxPredictor

log = logging.getLogger(__name__)

CALIBRATIONS = ("minmax", "entropy", "percentile")
# target ISA -> (activation type, reduce_range); x86 without VNNI saturates U8S8 products unless weights are 7-bit
TARGETS = {
    "avx2": ("uint8", True),  # e.g. the Tiago++'s Intel i7 (AVX2, no VNNI) and this AMD EPYC
    "avx512": ("uint8", True),  # AVX-512 without VNNI (Skylake-SP)
    "avx512_vnni": ("uint8", False),  # Cascade Lake and later, Zen 4
    "avx_vnni": ("uint8", False),  # Alder Lake and later client cores
    "arm64": ("int8", False),  # ARM's sdot kernels prefer symmetric int8
}


class QuantizationError(ValueError):
    """The int8 model failed a check (lists every failed check and what to try)."""


@dataclass(frozen=True)
class QuantizeConfig:
    name: str = ""  # output name; "" = "<src name>.int8"
    target: str = "avx2"  # target ISA (see TARGETS) or "host" (this machine's)
    calibration: str = "minmax"  # "minmax" | "entropy" | "percentile"
    percentile: float = 99.999  # for calibration = "percentile"
    calib_n: int = 512  # Training faces for calibration
    calib_source: str = ""  # FER2013 folder/CSV; "" = $FER2013_DIR
    # where in calib_source the calibration and agreement faces are drawn from: "train" = the training slice that
    # calib_data leaves (Training less its validation slice and dropped faces: what the pipeline's stages train
    # on), "Training" = the whole Training split
    calib_split: str = "train"
    calib_data: DataConfig = field(default_factory=DataConfig)  # the split for "train" (its source: calib_source)
    seed: int = 0
    per_channel: bool = True
    fallback_k: int = 0  # keep the k most quantization-sensitive nodes in float (0 = quantize everything)
    sensitivity_n: int = 64  # faces for the per-node sensitivity (qdq_loss_debug)
    eval_n: int = 1000  # held-out Training faces (disjoint from calibration) for agreement with fp32
    min_agreement: float = 0.95  # top-1 agreement with the fp32 model below this is an error
    bench_runs: int = 300  # latency runs per model (after warm-up), batch 1, 2 threads
    bench_warmup: int = 30
    bench_threads: int = 2
    require_faster: bool = False  # make a slower-than-fp32 int8 an error (it is always recorded)

    def __post_init__(self) -> None:
        errs = []
        if self.target != "host" and self.target not in TARGETS:
            errs.append(f"target must be 'host' or one of {sorted(TARGETS)}, got {self.target!r}")
        if self.calibration not in CALIBRATIONS:
            errs.append(f"calibration must be one of {list(CALIBRATIONS)}, got {self.calibration!r}")
        if not 90.0 <= self.percentile <= 100.0:
            errs.append(f"percentile must be in [90, 100], got {self.percentile}")
        if self.calib_n < 1:
            errs.append(f"calib_n must be >= 1, got {self.calib_n}")
        if self.calib_split not in CALIB_SPLITS:
            errs.append(f"calib_split must be one of {list(CALIB_SPLITS)}, got {self.calib_split!r}")
        if self.calib_data.source:
            errs.append(f"calib_data.source is {self.calib_data.source!r}: the faces' source is calib_source; set "
                        f"that instead")
        if self.fallback_k < 0:
            errs.append(f"fallback_k must be >= 0, got {self.fallback_k}")
        if self.sensitivity_n < 1:
            errs.append(f"sensitivity_n must be >= 1, got {self.sensitivity_n}")
        if self.eval_n < 1:
            errs.append(f"eval_n must be >= 1, got {self.eval_n}")
        if not 0.0 <= self.min_agreement <= 1.0:
            errs.append(f"min_agreement must be in [0, 1], got {self.min_agreement}")
        if self.bench_runs < 1 or self.bench_warmup < 0 or self.bench_threads < 1:
            errs.append("bench_runs >= 1, bench_warmup >= 0 and bench_threads >= 1 are required")
        if errs:
            raise ValueError("QuantizeConfig: " + "; ".join(errs))


# ------------------------------------------------------------------------------------------------ helpers
CALIB_SPLITS = ("train", "Training")


def calibration_pool(cfg: QuantizeConfig) -> np.ndarray:
    """The uint8 faces (N, 48, 48) that the calibration and agreement sets are drawn from: ``calib_source``'s
    training slice under ``calib_data`` (``ferry.splits.prepare_source``, as the pipeline's stages see it) or its
    whole Training split; FaceError when there is no FER2013 source (never the embedded default's drawn faces)."""
    path = resolve_data_dir(cfg.calib_source or None)
    if path is None:
        raise FaceError("no FER2013 source for the calibration faces: set FER2013_DIR (e.g. ../shared/data/fer2013) "
                        "or calib_source, or pass faces explicitly")
    faces = (load(path).split("Training").images if cfg.calib_split == "Training"
             else prepare_source(replace(cfg.calib_data, source=str(path))).train_x)
    if len(faces) == 0:
        raise FaceError(f"{path}: no Training faces to calibrate on (calib_split = {cfg.calib_split!r})")
    return faces


def resolve_target(target: str) -> tuple[str, str, bool]:
    """(target name, activation type, reduce_range) — "host" reads this machine's ISA flags."""
    if target == "host":
        import platform

        isa = hostinfo.isa()
        if platform.machine() in ("aarch64", "arm64"):
            target = "arm64"
        elif "avx512_vnni" in isa or "amx_int8" in isa:
            target = "avx512_vnni"
        elif "avx_vnni" in isa:
            target = "avx_vnni"
        elif "avx512f" in isa:
            target = "avx512"
        else:
            target = "avx2"
    act, reduce = TARGETS[target]
    return target, act, reduce


class _Reader(CalibrationDataReader):
    """CalibrationDataReader over a float32 NCHW array, in small batches."""

    def __init__(self, x: np.ndarray, batch: int = 32):
        self.x, self.batch, self.i = x, batch, 0

    def get_next(self) -> dict[str, np.ndarray] | None:
        if self.i >= len(self.x):
            return None
        out = {INPUT_NAME: self.x[self.i:self.i + self.batch]}
        self.i += self.batch
        return out

    def rewind(self) -> None:
        self.i = 0


def latency(path: str | Path, x: np.ndarray, runs: int, warmup: int, threads: int = 2) -> dict[str, float]:
    """Median and p95 wall latency (ms) of one ``sess.run`` on ``x``, after ``warmup`` runs."""
    sess = session(path, threads)
    feed = {INPUT_NAME: x}
    for _ in range(warmup):
        sess.run([OUTPUT_NAME], feed)
    t = np.empty(runs)
    for i in range(runs):
        t0 = time.perf_counter()
        sess.run([OUTPUT_NAME], feed)
        t[i] = time.perf_counter() - t0
    return {"median_ms": float(np.median(t) * 1e3), "p95_ms": float(np.percentile(t, 95) * 1e3),
            "min_ms": float(t.min() * 1e3), "runs": runs, "batch": int(len(x)), "threads": threads,
            "load_avg_1min": os.getloadavg()[0]}


def _quantize_once(prep: Path, dest: Path, x_calib: np.ndarray, cfg: QuantizeConfig, act: str, reduce: bool,
                   exclude: list[str]) -> None:
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    method = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
              "percentile": CalibrationMethod.Percentile}[cfg.calibration]
    extra: dict[str, Any] = {}
    if cfg.calibration == "percentile":
        extra["CalibPercentile"] = cfg.percentile
    quantize_static(
        str(prep), str(dest), _Reader(x_calib), quant_format=QuantFormat.QDQ, per_channel=cfg.per_channel,
        reduce_range=reduce, activation_type=QuantType.QUInt8 if act == "uint8" else QuantType.QInt8,
        weight_type=QuantType.QInt8, calibrate_method=method, nodes_to_exclude=exclude or None,
        extra_options=extra)


def node_sensitivity(float_path: Path, qdq_path: Path, x: np.ndarray, work: Path) -> list[dict[str, Any]]:
    """Per-node quantization sensitivity with ORT's qdq_loss_debug, worst first.

    For every compute node (Conv, Gemm, MatMul, Add) of the float model: the SQNR (dB, float model vs QDQ model)
    of its activation input and of the next quantized tensor downstream (a Conv's output is not quantized when a
    Relu follows it, so the walk goes on through single-consumer Relu/Clip/BatchNormalization). ``loss_db`` =
    input SQNR − output SQNR is the signal-to-noise the node costs; ``nodes`` is the group to keep in float."""
    from onnxruntime.quantization.qdq_loss_debug import (collect_activations, compute_activation_error,
                                                         create_activation_matching,
                                                         modify_model_output_intermediate_tensors)

    fa, qa = work / "float_aug.onnx", work / "qdq_aug.onnx"
    modify_model_output_intermediate_tensors(str(float_path), str(fa))
    modify_model_output_intermediate_tensors(str(qdq_path), str(qa))
    f_act = collect_activations(str(fa), _Reader(x))
    q_act = collect_activations(str(qa), _Reader(x))
    err = {k: v["xmodel_err"] for k, v in compute_activation_error(create_activation_matching(q_act, f_act)).items()
           if "xmodel_err" in v}
    model = onnx.load(str(float_path))
    inits = {t.name for t in model.graph.initializer}
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in model.graph.node:
        for i in node.input:
            consumers.setdefault(i, []).append(node)
    rows = []
    for node in model.graph.node:
        if node.op_type not in ("Conv", "Gemm", "MatMul", "Add"):
            continue
        act_in = [i for i in node.input if i and i not in inits and i in err]
        if not act_in or not node.output:
            continue
        group, out = [node], node.output[0]
        while out not in err:
            nxt = consumers.get(out, [])
            if len(nxt) != 1 or nxt[0].op_type not in ("Relu", "Clip", "BatchNormalization", "LeakyRelu"):
                break
            group.append(nxt[0])
            out = nxt[0].output[0]
        if out not in err:
            continue
        sq_in = min(err[i] for i in act_in)
        rows.append({"node": node.name, "op": node.op_type, "nodes": [g.name for g in group], "output": out,
                     "sqnr_in_db": float(sq_in), "sqnr_out_db": float(err[out]),
                     "loss_db": float(sq_in - err[out])})
    rows.sort(key=lambda r: -r["loss_db"])
    return rows


# ------------------------------------------------------------------------------------------------ the stage
def quantize(src: Artifact, cfg: QuantizeConfig, out_dir: str | Path, *, calib_faces: np.ndarray | None = None,
             eval_faces: np.ndarray | None = None, pool: np.ndarray | None = None) -> Artifact:
    """Quantize the ONNX fp32 artifact ``src`` to int8 (QDQ) in ``out_dir``; returns the int8 Artifact.

    ``calib_faces`` / ``eval_faces``: uint8 crops (N, h, w); default: disjoint draws (by ``cfg.seed``) from ``pool``
    — the faces of :func:`calibration_pool` that the caller already holds (the pipeline's prepared training
    slice) — or, without one, from :func:`calibration_pool` itself. Either way the record's config says where the
    faces came from, so quantizing the same source with it again gives the same bytes."""
    from onnxruntime.quantization import quant_pre_process

    if src.stage != "onnx":
        raise QuantizationError(f"{src.path}: quantize needs an 'onnx' artifact (from export.onnx_export), "
                                f"got stage {src.stage!r}")
    out_dir = Path(out_dir)
    pre = Preprocess.from_dict(src.preprocessing)
    if calib_faces is None or eval_faces is None:
        n_all = cfg.calib_n + max(cfg.sensitivity_n, 0)
        pool = draw_faces(calibration_pool(cfg) if pool is None else pool, n_all + cfg.eval_n, seed=cfg.seed)
        perm = np.random.default_rng(cfg.seed + 1).permutation(len(pool))
        calib_faces = pool[perm[:cfg.calib_n]] if calib_faces is None else calib_faces
        eval_faces = pool[perm[n_all:]] if eval_faces is None else eval_faces
    x_calib, x_eval = pre(list(calib_faces)), pre(list(eval_faces))
    x_sens = x_calib[:cfg.sensitivity_n]
    target, act, reduce = resolve_target(cfg.target)
    name = cfg.name or f"{src.name}.int8"
    dest = out_dir / f"{name}.onnx"
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-quantize-", dir=out_dir))
    try:
        prep = tmp / "prep.onnx"
        quant_pre_process(str(src.path), str(prep))
        qdq = tmp / "qdq.onnx"
        t0 = time.time()
        _quantize_once(prep, qdq, x_calib, cfg, act, reduce, [])
        calib_s = time.time() - t0
        sensitivity: list[dict[str, Any]] = []
        excluded: list[str] = []
        if cfg.fallback_k > 0:
            sensitivity = node_sensitivity(prep, qdq, x_sens, tmp)
            excluded = [n for r in sensitivity[:cfg.fallback_k] for n in r["nodes"]]
            log.info("quantize: keeping %d node(s) in float: %s", len(excluded),
                     ", ".join(f"{r['node']} ({r['op']}, {r['loss_db']:.1f} dB)" for r in sensitivity[:cfg.fallback_k]))
            _quantize_once(prep, qdq, x_calib, cfg, act, reduce, excluded)
        m = onnx.load(str(qdq))
        props = read_metadata(src.path)
        props.update({"parent_sha256": src.sha256, "ferry_name": name, "ferry_stage": "int8",
                      "quantization": json.dumps({"format": "QDQ", "activations": act, "weights": "int8",
                                                  "per_channel": cfg.per_channel, "reduce_range": reduce,
                                                  "calibration": cfg.calibration, "target": target,
                                                  "float_nodes": excluded})})
        set_metadata(m, props)
        save_info = save_onnx(m, dest, 2 * 1024 ** 3)
        # ---------------------------------------------------------------- checks and measurements
        f_logits = OnnxPredictor(src.path, pre).batch_scores(x_eval)
        q_logits = OnnxPredictor(dest, pre).batch_scores(x_eval)
        agreement = float((f_logits.argmax(1) == q_logits.argmax(1)).mean())
        max_diff = float(np.abs(f_logits - q_logits).max())
        lat_fp32 = latency(src.path, x_eval[:1], cfg.bench_runs, cfg.bench_warmup, cfg.bench_threads)
        lat_int8 = latency(dest, x_eval[:1], cfg.bench_runs, cfg.bench_warmup, cfg.bench_threads)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    speedup = lat_fp32["median_ms"] / lat_int8["median_ms"]
    faster = speedup > 1.0
    problems = []
    if not np.isfinite(q_logits).all():
        problems.append("int8 logits contain non-finite values")
    if agreement < cfg.min_agreement:
        problems.append(f"top-1 agreement with fp32 {agreement:.4f} < min_agreement {cfg.min_agreement} on "
                        f"{len(x_eval)} held-out faces; try calibration='percentile' or 'entropy', a larger "
                        f"calib_n, or fallback_k > 0")
    if cfg.require_faster and not faster:
        problems.append(f"int8 median {lat_int8['median_ms']:.3f} ms is not faster than fp32 "
                        f"{lat_fp32['median_ms']:.3f} ms (require_faster=true)")
    if problems:
        dest.unlink(missing_ok=True)
        raise QuantizationError(f"{dest}: {len(problems)} check(s) failed:\n  - " + "\n  - ".join(problems))
    if not faster:
        log.warning("quantize: int8 is SLOWER than its fp32 on this machine (%.3f ms vs %.3f ms median, batch 1, "
                    "%d threads, ISA %s) — recorded as int8_faster_than_fp32=false", lat_int8["median_ms"],
                    lat_fp32["median_ms"], cfg.bench_threads, hostinfo.isa())
    hw = hostinfo.hardware()
    metrics = {
        **save_info, "params": src.metrics.get("params"), "macs": src.metrics.get("macs"),
        "fp32_total_bytes": src.metrics.get("total_bytes"), "initializer_bytes": tensor_bytes(m),
        "size_ratio_vs_fp32": save_info["total_bytes"] / max(1, int(src.metrics.get("total_bytes") or 1)),
        "agreement_with_parent": agreement, "max_abs_diff_vs_parent": max_diff, "eval_n": int(len(x_eval)),
        "calib_n": int(len(x_calib)), "calibration_s": calib_s, "target": target, "activation_type": act,
        "reduce_range": reduce, "float_nodes": excluded, "sensitivity": sensitivity[:20],
        "latency_fp32": lat_fp32, "latency_int8": lat_int8, "speedup_vs_fp32": speedup,
        "int8_faster_than_fp32": faster, "hardware": hw,
    }
    art = Artifact.create(name=name, stage="int8", path=dest, config=asdict(cfg), preprocessing=pre.to_dict(),
                          parent=src, metrics=metrics)
    art.save()
    log.info("quantize: %s → %s, %.2f MB → %.2f MB, agreement with fp32 %.4f (n=%d), latency b1 %.3f → %.3f ms "
             "median (%.2f×, %s), target %s (%s acts, reduce_range=%s), host %s %s", src.name, dest.name,
             (src.metrics.get("total_bytes") or 0) / 1e6, save_info["total_bytes"] / 1e6, agreement, len(x_eval),
             lat_fp32["median_ms"], lat_int8["median_ms"], speedup, "faster" if faster else "SLOWER", target, act,
             reduce, hw["cpu"], hw["isa"])
    return art


# ------------------------------------------------------------------------------------------------ CLI
def main(argv: list[str] | None = None) -> int:
    return cfgio.stage_main(
        QuantizeConfig, quantize, argv, prog="ferry-quantize",
        description="Quantize an ONNX artifact to int8 (ORT static).", out="artifacts/int8", load=Artifact.load,
        inputs=[cfgio.Input("--src", "ONNX fp32 artifact (or its .artifact.json)")],
        config_help="TOML with QuantizeConfig keys", set_example='calibration="entropy" or fallback_k=2',
        errors=(QuantizationError, FaceError),
        summary=_summary)


def _summary(art: Artifact) -> dict[str, Any]:
    m = art.metrics
    return {"artifact": str(art.record_path), "total_bytes": m["total_bytes"],
            "agreement_with_parent": m["agreement_with_parent"], "speedup_vs_fp32": m["speedup_vs_fp32"],
            "int8_faster_than_fp32": m["int8_faster_than_fp32"]}


if __name__ == "__main__":
    raise SystemExit(main())
