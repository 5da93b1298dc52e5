"""Quantize stage: QDQ int8 with per-channel weights agrees with its fp32 parent on held-out fixture faces above a
stated threshold, records the int8-vs-fp32 latency honestly, keeps the most sensitive nodes in float on request,
and carries the metadata props forward."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest

from export import onnx_export as E
from export import quantize as Q
from models.predict import OnnxPredictor
from compress_helpers import PRE, faces, tiny_artifact

# The tiny fixture net (8/16 channels, trained 40 steps on drawn faces) must agree with its fp32 parent on at least
# this share of 192 held-out faces; a broken calibration or a wrong scale gives ~1/7.
MIN_AGREEMENT = 0.95


@pytest.fixture(scope="module")
def fp32(tmp_path_factory):
    src = tiny_artifact(tmp_path_factory.mktemp("src"), widths=(8, 16), depth=1, steps=40)
    crops = faces(32, seed=5)[0]
    return E.export(src, E.ExportConfig(parity_n=32), tmp_path_factory.mktemp("onnx"), faces=crops)


@pytest.fixture(scope="module")
def fixture_faces():
    calib = faces(128, seed=11)[0]
    held_out = faces(192, seed=12)[0]
    return calib, held_out


def _cfg(**kw) -> Q.QuantizeConfig:
    base = dict(bench_runs=20, bench_warmup=3, min_agreement=MIN_AGREEMENT, sensitivity_n=32)
    base.update(kw)
    return Q.QuantizeConfig(**base)


@pytest.fixture(scope="module")
def int8(fp32, fixture_faces, tmp_path_factory):
    calib, held = fixture_faces
    return Q.quantize(fp32, _cfg(), tmp_path_factory.mktemp("int8"), calib_faces=calib, eval_faces=held)


def test_int8_agrees_with_fp32(int8, fp32, fixture_faces):
    m = int8.metrics
    assert int8.stage == "int8" and int8.parent_sha256 == fp32.sha256
    assert m["agreement_with_parent"] >= MIN_AGREEMENT and m["eval_n"] == 192
    # independent recomputation of the agreement from the two files
    x = PRE(list(fixture_faces[1]))
    f = OnnxPredictor(fp32.path, PRE).batch_scores(x).argmax(1)
    q = OnnxPredictor(int8.path, PRE).batch_scores(x).argmax(1)
    assert abs(float((f == q).mean()) - m["agreement_with_parent"]) < 1e-9


def test_int8_is_really_quantized(int8):
    model = onnx.load(str(int8.path))
    ops = {n.op_type for n in model.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    int8_weights = [t for t in model.graph.initializer if t.data_type == onnx.TensorProto.INT8 and len(t.dims) == 4]
    assert int8_weights, "conv weights must be stored as int8"
    # per-channel: a conv weight's DequantizeLinear has one scale per output channel
    scales = {t.name: t for t in model.graph.initializer}
    per_channel = [n for n in model.graph.node if n.op_type == "DequantizeLinear" and n.input[0] in
                   {w.name for w in int8_weights} and len(scales[n.input[1]].dims) == 1 and scales[n.input[1]].dims[0] > 1]
    assert per_channel
    m = int8.metrics
    assert m["activation_type"] == "uint8" and m["reduce_range"] is True and m["target"] == "avx2"


def test_latency_is_measured_and_recorded_honestly(int8):
    m = int8.metrics
    for k in ("latency_fp32", "latency_int8"):
        assert m[k]["median_ms"] > 0 and m[k]["p95_ms"] >= m[k]["median_ms"] and m[k]["threads"] == 2
    assert m["int8_faster_than_fp32"] == (m["latency_fp32"]["median_ms"] > m["latency_int8"]["median_ms"])
    assert m["speedup_vs_fp32"] == pytest.approx(m["latency_fp32"]["median_ms"] / m["latency_int8"]["median_ms"])
    assert "isa" in m["hardware"]


def test_metadata_carried_forward(int8, fp32):
    props = E.read_metadata(int8.path)
    assert props["parent_sha256"] == fp32.sha256 and props["ferry_stage"] == "int8"
    assert json.loads(props["preprocessing"]) == PRE.to_dict() and len(json.loads(props["labels"])) == 7
    q = json.loads(props["quantization"])
    assert q["format"] == "QDQ" and q["per_channel"] and q["calibration"] == "minmax"


def test_float_fallback_keeps_the_worst_node_float(fp32, fixture_faces, tmp_path):
    calib, held = fixture_faces
    art = Q.quantize(fp32, _cfg(fallback_k=1, calibration="percentile", name="fb"), tmp_path,
                     calib_faces=calib, eval_faces=held)
    sens = art.metrics["sensitivity"]
    assert sens and all("loss_db" in r for r in sens)
    assert sens == sorted(sens, key=lambda r: -r["loss_db"])
    kept = art.metrics["float_nodes"]
    assert kept == sens[0]["nodes"]
    model = onnx.load(str(art.path))
    producers = {o: n for n in model.graph.node for o in n.output}
    inits = {t.name for t in model.graph.initializer}
    conv = next(n for n in model.graph.node if n.name == kept[0])
    w = conv.input[1]  # a float node reads its weight as a plain float initializer, not through DequantizeLinear
    assert w in inits and (w not in producers)
    assert art.metrics["agreement_with_parent"] >= MIN_AGREEMENT


def test_agreement_below_threshold_is_an_error(fp32, fixture_faces, tmp_path):
    calib, held = fixture_faces
    with pytest.raises(Q.QuantizationError, match="agreement"):
        Q.quantize(fp32, _cfg(min_agreement=1.0, calib_n=1), tmp_path, calib_faces=calib[:1], eval_faces=held)
    assert not list(tmp_path.glob("*.onnx"))  # no artifact left that looks complete


def test_config_validation_and_targets():
    with pytest.raises(ValueError) as e:
        Q.QuantizeConfig(target="sse2", calibration="kl", calib_n=0)
    for part in ("target", "calibration", "calib_n"):
        assert part in str(e.value)
    assert Q.resolve_target("avx2")[1:] == ("uint8", True)
    assert Q.resolve_target("avx512_vnni")[1:] == ("uint8", False)
    assert Q.resolve_target("arm64")[1:] == ("int8", False)
    assert Q.resolve_target("host")[0] in Q.TARGETS


def test_quantize_refuses_a_torch_artifact(tmp_path):
    src = tiny_artifact(tmp_path, widths=(8,), depth=1, steps=1)
    with pytest.raises(Q.QuantizationError, match="onnx"):
        Q.quantize(src, _cfg(), tmp_path)


def test_calibration_faces_come_from_the_split_the_config_names(tmp_path, monkeypatch):
    """``calib_split = "train"`` (the default): the training slice ``calib_data`` leaves, the faces the pipeline's
    stages train on; ``"Training"``: the whole split. The source is ``calib_source`` alone, and without one there
    are no calibration faces (never the embedded default's drawn ones)."""
    from ferry import synthetic
    from ferry.data import load
    from ferry.splits import DataConfig, prepare_source

    root = synthetic.generate(tmp_path / "emb", train_per_class=10, test_per_class=3)
    train = Q.calibration_pool(Q.QuantizeConfig(calib_source=str(root), calib_data=DataConfig(val_fraction=0.2)))
    want = prepare_source(DataConfig(source=str(root), val_fraction=0.2)).train_x
    assert np.array_equal(train, want)
    whole = Q.calibration_pool(Q.QuantizeConfig(calib_source=str(root), calib_split="Training"))
    assert np.array_equal(whole, load(root).split("Training").images) and len(whole) > len(train)
    monkeypatch.delenv("FER2013_DIR", raising=False)
    with pytest.raises(E.FaceError, match="calib_source"):
        Q.calibration_pool(Q.QuantizeConfig())
    with pytest.raises(ValueError, match="calib_split") as bad:
        Q.QuantizeConfig(calib_split="val", calib_data=DataConfig(source="/x"))
    assert "set that instead" in str(bad.value)  # both problems in one error
