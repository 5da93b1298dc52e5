"""The per-layer time bench: the profiler's kernel times are summed under the graph's own conv names (fused
QLinearConv "_token_N" and fp32 NCHWc "<ReLU output>_nchwc" kernels included), warm-up runs are left out, and
each conv's MACs come from its weight and output shapes."""

from __future__ import annotations

import pytest

from benchmarks import bench_layer_time as bench


def _ev(name: str, ts: int, dur: float, op: str = "Conv", cat: str = "Node") -> dict:
    return {"cat": cat, "name": name, "ts": ts, "dur": dur, "args": {"op_name": op}}


def test_kernel_times_leave_out_the_warm_up_and_strip_fused_suffixes() -> None:
    trace = [_ev("model_run", 0, 0, cat="Session"), _ev("a/Conv_token_3_kernel_time", 1, 100.0, "QLinearConv"),
             _ev("model_run", 10, 0, cat="Session"), _ev("a/Conv_token_3_kernel_time", 11, 5.0, "QLinearConv"),
             _ev("r/Relu_output_0_nchwc_kernel_time", 12, 7.0), _ev("a/Conv_token_3_fence_before", 13, 50.0),
             _ev("model_run", 20, 0, cat="Session"), _ev("a/Conv_token_3_kernel_time", 21, 6.0, "QLinearConv")]
    t = bench.node_times(trace, skip_runs=1)
    assert t == {"a/Conv": {"us": 11.0, "op": "QLinearConv"}, "r/Relu_output_0": {"us": 7.0, "op": "Conv"}}
    assert bench.node_times(trace)["a/Conv"]["us"] == 111.0
    with pytest.raises(ValueError, match="warm-up"):
        bench.node_times(trace, skip_runs=3)


def test_conv_macs_and_the_names_fused_kernels_carry(tmp_path) -> None:
    from export.onnx_export import torch_to_onnx
    from ferry_robot.preprocess import Preprocess
    from models import registry

    m = registry.build("fer_vgg", widths=(4, 8), depth=1).eval()
    path = tmp_path / "m.onnx"
    torch_to_onnx(m, Preprocess(), path)
    convs, alias = bench.conv_macs(path)
    assert sorted(c["macs"] for c in convs.values()) == sorted([4 * 1 * 9 * 48 * 48, 8 * 4 * 9 * 24 * 24])
    assert sum(c["macs"] for c in convs.values()) == registry.count_macs(m, (1, 1, 48, 48)) - 8 * 7  # less the head
    # an fp32 Conv + ReLU is profiled under the ReLU's output: it maps back to the conv
    assert set(alias.values()) == set(convs) and len(alias) >= 2 * len(convs)


def test_a_missing_model_names_the_fix(tmp_path) -> None:
    with pytest.raises(SystemExit, match="model.onnx"):
        bench.model_path(str(tmp_path))
