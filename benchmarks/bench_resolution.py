"""Input resolution as a compression axis: one trained checkpoint at several input sizes, before any retraining.

Every ferry student is fully convolutional up to a global average pool, so the same weights run at any input size,
and MACs scale with its square (a 40-px input costs (40/48)^2 = 0.69 of a 48-px one). This script measures, for a
committed checkpoint and a list of sizes, what the size alone does, with no fine-tuning at the new size:

- MACs (``models.registry.count_macs``) at each size;
- validation accuracy (the checkpoint's own validation slice of Training: its record's ``[distill] data``), torch
  fp32 and the int8 graph, no TTA — what a size is chosen on (PublicTest is not read);
- int8 ``session.run`` latency at batch 1 (model only), 2 intra-op threads pinned to 2 cores, in interleaved rounds
  (round r times every size, in a rotated order, so host drift hits all alike): median / p95 of the pooled samples
  and each size's p95 relative to the first size's, per round (median over rounds).

The int8 graphs are quantized as the pipeline does (``export.quantize``: QDQ, per-channel, MinMax on 512 training
faces, the AVX2 target's uint8 activations), from a fresh fp32 export at each size. Zero-shot accuracy at another
size is a lower bound for what a KD fine-tune at that size reaches; the latency is what the size buys.

Run alone on the machine (not beside a training)::

    FER2013_DIR=../shared/data/fer2013 .venv/bin/python benchmarks/bench_resolution.py \\
        models/reference/fer_vgg_w48.fer2013.pruned30.ens3kd.context60.pruned12.kd25.safetensors \\
        --sizes 48,44,40,36 --rounds 10 --out docs/bench/resolution_fast90kd

Output: ``OUT.json`` (every figure, the host) and ``OUT.md`` (the table).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def parse_sizes(text: str) -> list[int]:
    """"48,44,40" -> [48, 44, 40]; each a positive int, no repeats."""
    try:
        sizes = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise SystemExit(f"--sizes: {text!r} is not a comma-separated list of ints (e.g. 48,44,40)") from None
    if not sizes or any(s < 8 for s in sizes) or len(set(sizes)) != len(sizes):
        raise SystemExit(f"--sizes: {text!r}: give distinct sizes >= 8 px")
    return sizes


def rotated(items: list, r: int) -> list:
    """Round ``r``'s order: the list rotated by ``r`` (every item leads once in ``len(items)`` rounds)."""
    k = r % len(items)
    return items[k:] + items[:k]


def round_ratio(per_round: list[dict[int, float]], size: int, ref: int) -> float:
    """Median over the rounds of ``size``'s p95 divided by ``ref``'s in the same round (each round times every
    size, so a host that drifts between rounds cancels out, and one disturbed round does not move it)."""
    return float(np.median([pr[size] / pr[ref] for pr in per_round]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="a ferry .safetensors checkpoint with its .artifact.json record")
    ap.add_argument("--sizes", default="48,44,40,36", help="input sizes in px, the first the reference")
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--runs", type=int, default=200, help="timed runs per size per round (after 20 warm-up)")
    ap.add_argument("--out", required=True, help="output stem: OUT.json and OUT.md")
    args = ap.parse_args(argv)

    import torch
    from onnxruntime.quantization import quant_pre_process

    from export.onnx_export import INPUT_NAME, OUTPUT_NAME, torch_to_onnx
    from export.quantize import QuantizeConfig, _quantize_once, resolve_target
    from ferry import hostinfo
    from ferry.ort import session
    from ferry.splits import DataConfig, draw_faces, prepare_source
    from ferry.stats import latency_summary
    from ferry_robot.preprocess import Preprocess
    from models import checkpoint, registry
    from models.artifact import Artifact
    from profiles.measure import pin_cores

    sizes = parse_sizes(args.sizes)
    ckpt = Path(args.checkpoint)
    art = Artifact.load(str(ckpt) + ".artifact.json") if Path(str(ckpt) + ".artifact.json").exists() else None
    if art is None:
        raise SystemExit(f"{ckpt}: no {ckpt.name}.artifact.json beside it (its record names its validation slice)")
    data_cfg = DataConfig(**{k: v for k, v in art.config.get("data", {}).items()
                             if k in {f.name for f in dataclasses.fields(DataConfig)}})
    source = os.environ.get("FER2013_DIR") or data_cfg.source
    if not source or not Path(source).exists():
        raise SystemExit("no FER2013 source: set FER2013_DIR=../shared/data/fer2013")
    data_cfg = dataclasses.replace(data_cfg, source=source)
    torch.set_num_threads(2)
    cores = pin_cores(2)
    model, card = checkpoint.load_model(ckpt)
    base = Preprocess.from_dict(card["preprocessing"])
    split = prepare_source(data_cfg)  # 48-px source faces; each size resizes them itself
    calib = draw_faces(split.train_x, QuantizeConfig().calib_n, seed=0)
    target, act, reduce = resolve_target("avx2")
    rows: list[dict] = []
    work = Path(tempfile.mkdtemp(prefix="bench-resolution-"))
    for s in sizes:
        pre = dataclasses.replace(base, size=(s, s))
        x_val = pre(list(split.val_x))
        with torch.no_grad():
            logits = torch.cat([model(torch.from_numpy(x_val[i:i + 512])) for i in range(0, len(x_val), 512)])
        acc_torch = float((logits.argmax(1).numpy() == split.val_y).mean())
        fp32, prep, q = work / f"{s}.onnx", work / f"{s}.prep.onnx", work / f"{s}.int8.onnx"
        torch_to_onnx(model, pre, fp32)
        quant_pre_process(str(fp32), str(prep))
        _quantize_once(prep, q, pre(list(calib)), QuantizeConfig(), act, reduce, [])
        sess = session(q, 2)
        pred = np.concatenate([sess.run([OUTPUT_NAME], {INPUT_NAME: x_val[i:i + 256]})[0].argmax(1)
                               for i in range(0, len(x_val), 256)])
        rows.append({"size": s, "macs": int(registry.count_macs(model, (1, pre.channels, s, s))),
                     "val_torch": acc_torch, "val_int8": float((pred == split.val_y).mean()),
                     "n_val": int(len(split.val_y)), "int8_bytes": q.stat().st_size, "path": str(q),
                     "x": x_val[:1]})
        print(f"{s} px: {rows[-1]['macs'] / 1e6:.1f} M MACs, val torch {acc_torch:.4f} int8 {rows[-1]['val_int8']:.4f}",
              flush=True)

    sessions = {r["size"]: session(r["path"], 2) for r in rows}
    samples: dict[int, list[float]] = {s: [] for s in sizes}
    per_round: list[dict[int, float]] = []
    busy = hostinfo.CpuClock(cores)
    for r in range(args.rounds):
        this: dict[int, float] = {}
        for s in rotated(sizes, r):
            sess, feed = sessions[s], {INPUT_NAME: next(x["x"] for x in rows if x["size"] == s)}
            for _ in range(20):
                sess.run([OUTPUT_NAME], feed)
            t = np.empty(args.runs)
            for i in range(args.runs):
                t0 = time.perf_counter()
                sess.run([OUTPUT_NAME], feed)
                t[i] = time.perf_counter() - t0
            samples[s].extend(t.tolist())
            this[s] = float(np.percentile(t, 95) * 1e3)
        per_round.append(this)
        print(f"round {r + 1}/{args.rounds}: " + ", ".join(f"{s} px p95 {this[s]:.3f} ms" for s in sizes), flush=True)
    ref = sizes[0]
    model_name, flags = hostinfo.cpu_model_and_flags()
    for row in rows:
        s = row.pop("size")
        row.pop("x")
        row.pop("path")
        lat = latency_summary(np.asarray(samples[s]) * 1e3)
        row.update({"size": s, "median_ms": lat["median_ms"], "p95_ms": lat["p95_ms"],
                    "p95_ratio": round_ratio(per_round, s, ref)})
    out = {"checkpoint": str(ckpt), "sizes": sizes, "rounds": args.rounds, "runs": args.runs, "rows": rows,
           "per_round_p95_ms": [{str(k): v for k, v in pr.items()} for pr in per_round],
           "host": {"cpu": model_name, "cpu_id": hostinfo.cpu_id(), "isa": hostinfo.isa(flags), "cores": cores,
                    "others_share": busy.others(),
                    "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")},
           "quantization": {"target": target, "activations": act, "reduce_range": reduce}}
    stem = Path(args.out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    stem.with_suffix(".json").write_text(json.dumps(out, indent=1) + "\n")
    h = out["host"]
    share = "unknown" if h["others_share"] is None else f"{h['others_share']:.2f}"
    md = [f"# Input resolution, no retraining: `{ckpt.name}`", "",
          f"Host: {h['cpu']} ({h['cpu_id']}), ISA {' '.join(h['isa'])}, cores {h['cores']}, {h['date']}; "
          f"others' share of the pinned cores {share}. int8 QDQ ({target}), batch 1, model only, "
          f"{args.rounds} interleaved rounds x {args.runs} runs. Validation n = {rows[0]['n_val']}, no TTA.", "",
          "| input | MACs | val torch fp32 | val int8 | int8 p50 / p95 ms | p95 / first size's (median over rounds) |",
          "|---|---|---|---|---|---|"]
    md += [f"| {r['size']} px | {r['macs'] / 1e6:.1f} M | {r['val_torch']:.4f} | {r['val_int8']:.4f} | "
           f"{r['median_ms']:.3f} / {r['p95_ms']:.3f} | {r['p95_ratio']:.2f} |" for r in rows]
    stem.with_suffix(".md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
