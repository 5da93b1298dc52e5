"""Where an int8 graph's time goes, layer by layer, against where its MACs are: ONNX Runtime's own profiler.

Latency on the AVX2 host has scaled with MACs across the fast graphs (BENCHMARKS "The fast artifact, fourth try":
16.5 ns per kMAC on Zen 2), but a layer's share of the time need not be its share of the MACs: a conv
at 48 x 48 with few channels moves more bytes per MAC than one at 6 x 6 with many. If the early, wide-map layers
cost more than their MACs, pruning them harder buys more latency per accuracy lost than a uniform ratio does.

For each ONNX model (an int8 artifact or a bundle folder): a session with ``enable_profiling`` (the pipeline's
session options otherwise: 2 intra-op threads, pinned to 2 cores), ``--runs`` batch-1 runs on one input after 50
warm-up runs, then ONNX Runtime's per-node kernel times (``cat == "Node"``, ``name`` ending in ``_kernel_time``)
summed per node over the timed runs. Each convolution's MACs come from its weight shape and output size (shape
inference on the graph); a fused QLinearConv / Conv node carries its conv's name. Output: the share of time and of
MACs per conv, and ns per MAC, in a table.

Run alone on the machine (not beside a training)::

    .venv/bin/python benchmarks/bench_layer_time.py models/release/fer2013_w48p30p12_ens3_context60_fast90kd \\
        --runs 2000 --out docs/bench/layer_time_fast90kd

Output: ``OUT.json`` and ``OUT.md``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import re
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

WARMUP = 50


def model_path(arg: str) -> Path:
    """A bundle folder's model.onnx, or the ONNX file itself."""
    p = Path(arg)
    if p.is_dir():
        p = p / "model.onnx"
    if not p.is_file():
        raise SystemExit(f"{arg}: no ONNX model there (give an .onnx file or a bundle folder with model.onnx)")
    return p


def conv_macs(model_file: Path) -> tuple[dict[str, dict], dict[str, str]]:
    """({conv node name: {"macs", "out_hw", "cin", "cout"}} for every Conv / QLinearConv / ConvInteger, from its
    weight's shape and its output's inferred spatial size (batch 1); {tensor name: conv name} for the tensors the
    conv and the ReLU / Q / DQ after it write, which ONNX Runtime's fused fp32 kernels are named after)."""
    import onnx
    from onnx import numpy_helper, shape_inference

    m = onnx.load(str(model_file))
    graph = m.graph
    dims = {}
    for vi in list(graph.input) + list(graph.output) + list(graph.value_info):
        d = [x.dim_value for x in vi.type.tensor_type.shape.dim]
        dims[vi.name] = d
    if not any(len(d) == 4 for d in dims.values()) or len(dims) < 4:
        inferred = shape_inference.infer_shapes(m)
        for vi in list(inferred.graph.value_info) + list(inferred.graph.output):
            dims[vi.name] = [x.dim_value for x in vi.type.tensor_type.shape.dim]
    inits = {t.name: numpy_helper.to_array(t).shape for t in graph.initializer}
    # QDQ graphs: the conv's weight input is a DequantizeLinear's output; follow it to the initializer
    producer = {o: n for n in graph.node for o in n.output}

    def weight_shape(name: str) -> tuple | None:
        if name in inits:
            return inits[name]
        n = producer.get(name)
        if n is not None and n.op_type in ("DequantizeLinear", "QuantizeLinear", "Identity"):
            return weight_shape(n.input[0])
        return None

    out = {}
    alias: dict[str, str] = {}  # a tensor the conv (or its ReLU / Q / DQ) writes -> the conv's name
    for n in graph.node:  # ONNX keeps nodes in topological order
        if n.op_type in ("Relu", "Clip", "QuantizeLinear", "DequantizeLinear") and n.input and n.input[0] in alias:
            alias[n.output[0]] = alias[n.input[0]]
        if n.op_type not in ("Conv", "QLinearConv", "ConvInteger"):
            continue
        alias[n.output[0]] = n.name
        w = weight_shape(n.input[3] if n.op_type == "QLinearConv" else n.input[1])
        o = dims.get(n.output[0])
        if w is None or not o or len(o) != 4 or not all(o[2:]):
            continue
        cout, cin_g, kh, kw = w
        out[n.name] = {"macs": int(cout * cin_g * kh * kw * o[2] * o[3]), "out_hw": [o[2], o[3]],
                       "cin": int(cin_g), "cout": int(cout)}
    return out, alias


def node_times(trace: list[dict], skip_runs: int = 0) -> dict[str, dict]:
    """{node name: {"us": total kernel µs, "op": the kernel's op}} from an ONNX Runtime profile (its ``Node``
    events' ``*_kernel_time``, under the graph's node names), leaving out the events of the first ``skip_runs``
    runs (the warm-up; a run is a ``model_run`` event)."""
    starts = sorted(ev["ts"] for ev in trace if ev.get("name") == "model_run")
    if skip_runs and len(starts) <= skip_runs:
        raise ValueError(f"the profile has {len(starts)} runs, fewer than the {skip_runs} warm-up runs to skip")
    since = starts[skip_runs] if skip_runs else -1
    t: dict[str, dict] = {}
    for ev in trace:
        if ev.get("cat") == "Node" and str(ev.get("name", "")).endswith("_kernel_time") and ev["ts"] >= since:
            # a node ONNX Runtime fused or rewrote keeps its name plus "_token_N"
            # (QDQ + Conv -> QLinearConv), an fp32 Conv + ReLU fused to NCHWc is named "<its output>_nchwc"
            name = re.sub(r"(_token_\d+|_nchwc)$", "", ev["name"][: -len("_kernel_time")])
            row = t.setdefault(name, {"us": 0.0, "op": ev.get("args", {}).get("op_name", "?")})
            row["us"] += float(ev.get("dur", 0))
    return t


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+", help="int8 ONNX files or bundle folders")
    ap.add_argument("--runs", type=int, default=2000)
    ap.add_argument("--out", required=True, help="output stem: OUT.json and OUT.md")
    args = ap.parse_args(argv)

    import onnxruntime as ort

    from export.onnx_export import INPUT_NAME, OUTPUT_NAME
    from ferry import hostinfo
    from ferry.ort import session_options
    from profiles.measure import pin_cores

    cores = pin_cores(2)
    results = []
    tmp = Path(tempfile.mkdtemp(prefix="bench-layer-time-"))
    for arg in args.models:
        path = model_path(arg)
        so = session_options(2)
        so.enable_profiling = True
        so.profile_file_prefix = str(tmp / path.parent.name)
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        shape = [d if isinstance(d, int) else 1 for d in sess.get_inputs()[0].shape]
        x = np.random.default_rng(0).standard_normal(shape).astype(np.float32)
        for _ in range(WARMUP + args.runs):
            sess.run([OUTPUT_NAME], {INPUT_NAME: x})
        trace_file = sess.end_profiling()
        full = node_times(json.load(open(trace_file)), skip_runs=WARMUP)
        os.unlink(trace_file)
        convs, alias = conv_macs(path)
        merged: dict[str, dict] = {}
        for k, v in full.items():  # under the graph's conv names; two kernels of one conv add up
            row = merged.setdefault(k if k in convs else alias.get(k, k), {"us": 0.0, "op": v["op"]})
            row["us"] += v["us"]
        full = merged
        times = {k: v["us"] / args.runs for k, v in full.items()}  # µs per run
        by_op: dict[str, float] = defaultdict(float)
        total_t = sum(times.values())
        total_m = sum(c["macs"] for c in convs.values())
        rows = []
        for name, c in convs.items():
            t = times.get(name, 0.0)
            rows.append({"node": name, **c, "us": t, "time_share": t / total_t if total_t else 0.0,
                         "mac_share": c["macs"] / total_m if total_m else 0.0,
                         "ns_per_mac": (t * 1e3 / c["macs"]) if c["macs"] else None})
        for k, v in full.items():
            if k not in convs:
                by_op[v["op"]] += v["us"] / args.runs
        other = total_t - sum(r["us"] for r in rows)
        results.append({"model": str(path), "input": shape, "macs": total_m, "us_per_run": total_t,
                        "other_nodes_us": other, "other_by_op_us": dict(by_op), "convs": rows})
        print(f"{path}: {total_t:.0f} µs of kernels per run, {total_m / 1e6:.1f} M conv MACs", flush=True)
    model_name, flags = hostinfo.cpu_model_and_flags()
    host = {"cpu": model_name, "cpu_id": hostinfo.cpu_id(), "isa": hostinfo.isa(flags), "cores": cores,
            "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "onnxruntime": ort.__version__}
    stem = Path(args.out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    stem.with_suffix(".json").write_text(json.dumps({"host": host, "runs": args.runs, "results": results},
                                                    indent=1) + "\n")
    md = ["# Per-layer kernel time against MACs (ONNX Runtime profiler)", "",
          f"Host: {host['cpu']} ({host['cpu_id']}), ISA {' '.join(host['isa'])}, cores {cores}, {host['date']}, "
          f"onnxruntime {host['onnxruntime']}; batch 1, {args.runs} runs after warm-up, 2 intra-op threads. Times "
          "are kernel times summed per node (the profiler's own overhead inflates short nodes alike).", ""]
    for r in results:
        md += [f"## `{r['model']}`", "",
               f"{r['us_per_run']:.0f} µs of kernels per run; {r['macs'] / 1e6:.1f} M conv MACs; "
               f"non-conv nodes {r['other_nodes_us']:.0f} µs ("
               + ", ".join(f"{op} {us:.0f}" for op, us in sorted(r["other_by_op_us"].items(), key=lambda kv: -kv[1]))
               + ").", "",
               "| conv | cin → cout | output | MACs | µs per run | share of time | share of MACs | ns per kMAC |",
               "|---|---|---|---|---|---|---|---|"]
        md += [f"| `{c['node']}` | {c['cin']} → {c['cout']} | {c['out_hw'][0]}×{c['out_hw'][1]} | "
               f"{c['macs'] / 1e6:.1f} M | {c['us']:.1f} | {c['time_share']:.1%} | {c['mac_share']:.1%} | "
               f"{(c['ns_per_mac'] or 0) * 1e3:.2f} |" for c in r["convs"]]
        md.append("")
    stem.with_suffix(".md").write_text("\n".join(md))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
