"""Side-by-side benchmark of the compression chain, in one process, pinned to 2 cores.

    FER2013_DIR=../shared/data/fer2013 python benchmarks/bench_compress.py --root artifacts/reference

Rows: the PyTorch teacher, teacher fp32 ONNX, student fp32 ONNX (when a student exists), pruned fp32 ONNX, pruned
int8 ONNX. Missing fp32 ONNX exports of the teacher/student are made on the fly with ``export.onnx_export``
(into ``<root>/onnx``). For each: file size, median and p95 latency at batch 1 and 4 (``intra_op_num_threads=2``,
``torch.set_num_threads(2)``, ``os.sched_setaffinity`` to 2 cores; warm-up, then rounds interleaved across the
models so drift hits all of them alike), PublicTest accuracy with its 98 % Wilson CI, and the paired difference
against the parent with its 98 % CI and the exact McNemar p. Writes ``docs/bench/compress.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import os
import platform
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from export import onnx_export as E  # noqa: E402
from ferry.data import load, resolve_data_dir  # noqa: E402
from ferry.io import write_bytes_atomic, write_json_atomic  # noqa: E402
from ferry_robot.preprocess import Preprocess  # noqa: E402
from models.artifact import Artifact  # noqa: E402
from models.checkpoint import load_model  # noqa: E402
from ferry.hostinfo import hardware  # noqa: E402
from ferry import stats  # noqa: E402

log = logging.getLogger("bench_compress")


@dataclass
class Row:
    key: str
    label: str
    kind: str  # "torch fp32" | "onnx fp32" | "onnx int8"
    art: Artifact
    run: Callable[[np.ndarray], np.ndarray]  # float32 NCHW -> logits
    pre: Preprocess
    parent: str | None  # key of the row it is compared with
    bytes: int = 0
    params: int | None = None
    macs: int | None = None
    lat: dict[int, list[float]] = field(default_factory=dict)
    correct: np.ndarray | None = None


def pin(threads: int) -> list[int]:
    cpus = sorted(os.sched_getaffinity(0))[:threads]
    os.sched_setaffinity(0, cpus)
    torch.set_num_threads(threads)
    return cpus


def one(folder: Path, pattern: str) -> Path | None:
    files = sorted(p for p in folder.glob(pattern) if not p.name.startswith(".tmp"))
    return files[-1] if files else None


def onnx_for(root: Path, parent: Artifact, stage: str = "onnx") -> Artifact | None:
    for p in sorted((root / stage).glob("*.onnx")) if (root / stage).exists() else []:
        try:
            a = Artifact.load(p)
        except Exception:  # noqa: BLE001 - a foreign file in the folder is not ours to judge
            continue
        if a.parent_sha256 == parent.sha256:
            return a
    return None


def torch_runner(art: Artifact, threads: int) -> tuple[Callable[[np.ndarray], np.ndarray], dict[str, Any]]:
    model, card = load_model(art.path)
    model.eval()

    def run(x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return model(torch.from_numpy(x)).numpy()

    return run, card


def onnx_runner(art: Artifact, threads: int) -> Callable[[np.ndarray], np.ndarray]:
    sess = E.session(art.path, threads)

    def run(x: np.ndarray) -> np.ndarray:
        return sess.run([E.OUTPUT_NAME], {E.INPUT_NAME: x})[0]

    return run


def total_bytes(art: Artifact) -> int:
    return int(art.metrics.get("total_bytes") or art.path.stat().st_size)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", default="artifacts/reference", help="folder with teacher/ student/ pruned/ onnx/ int8/")
    ap.add_argument("--data", default="", help="FER2013 folder/CSV (default $FER2013_DIR)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=300, help="timed runs per model and batch size (over all rounds)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds the runs are split into")
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--batches", default="1,4")
    ap.add_argument("--out", default="docs/bench/compress.md")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S", stream=sys.stderr)
    root = Path(args.root)
    cpus = pin(args.threads)
    batches = [int(b) for b in args.batches.split(",")]
    hw = hardware()
    load_avg = os.getloadavg()

    # ------------------------------------------------------------------ the models
    teacher_p = one(root / "teacher", "*.safetensors")
    if teacher_p is None:
        raise SystemExit(f"{root}/teacher: no teacher checkpoint yet")
    teacher = Artifact.load(teacher_p)
    student_p = one(root / "student", "*.safetensors")
    student = Artifact.load(student_p) if student_p else None
    pruned_p = one(root / "pruned", "*.safetensors")
    pruned = Artifact.load(pruned_p) if pruned_p else None
    rows: list[Row] = []
    run, card = torch_runner(teacher, args.threads)
    rows.append(Row("teacher_torch", f"PyTorch teacher ({teacher.name})", "torch fp32", teacher, run,
                    Preprocess.from_dict(card["preprocessing"]), None, teacher.path.stat().st_size,
                    teacher.metrics.get("params"), teacher.metrics.get("macs")))
    for key, base, parent_key in (("teacher_onnx", teacher, "teacher_torch"), ("student_onnx", student,
                                                                               "teacher_torch"),
                                  ("pruned_onnx", pruned, None)):
        if base is None:
            log.warning("no %s artifact under %s; its row is left out", key.split("_")[0], root)
            continue
        art = onnx_for(root, base)
        if art is None:
            log.info("exporting %s to ONNX for the benchmark", base.name)
            art = E.export(base, E.ExportConfig(), root / "onnx")
        if key == "pruned_onnx":  # compared with whatever was pruned (teacher or student)
            parent_key = "teacher_torch" if base.parent_sha256 == teacher.sha256 else "student_onnx"
        label = {"teacher_onnx": "teacher fp32 ONNX", "student_onnx": f"student fp32 ONNX ({base.name})",
                 "pruned_onnx": f"pruned fp32 ONNX ({base.name})"}[key]
        rows.append(Row(key, label, "onnx fp32", art, onnx_runner(art, args.threads),
                        Preprocess.from_dict(art.preprocessing), parent_key, total_bytes(art),
                        art.metrics.get("params"), art.metrics.get("macs")))
        if key == "pruned_onnx":
            q = onnx_for(root, art, "int8")
            if q is None:
                log.warning("no int8 artifact for %s under %s/int8", art.name, root)
            else:
                rows.append(Row("pruned_int8", f"pruned int8 ONNX ({q.name})", "onnx int8", q,
                                onnx_runner(q, args.threads), Preprocess.from_dict(q.preprocessing), "pruned_onnx",
                                total_bytes(q), q.metrics.get("params"), q.metrics.get("macs")))

    # ------------------------------------------------------------------ accuracy on PublicTest
    src = resolve_data_dir(args.data or None)
    if src is None:
        raise SystemExit("set FER2013_DIR or --data: the benchmark reports PublicTest accuracy")
    test = load(src).split("PublicTest")
    for r in rows:
        x = r.pre(list(test.images))
        logits = np.concatenate([r.run(x[i:i + 256]) for i in range(0, len(x), 256)])
        r.correct = logits.argmax(1) == test.labels
        log.info("%s: PublicTest %.4f (n=%d)", r.label, r.correct.mean(), len(x))

    # ------------------------------------------------------------------ latency, interleaved rounds
    face_x = {r.key: r.pre(list(test.images[:max(batches)])) for r in rows}
    for r in rows:
        for b in batches:
            for _ in range(args.warmup):
                r.run(face_x[r.key][:b])
            r.lat[b] = []
    per_round = max(1, args.runs // args.rounds)
    for rnd in range(args.rounds):
        for r in rows:
            for b in batches:
                x = face_x[r.key][:b]
                t = r.lat[b]
                for _ in range(per_round):
                    t0 = time.perf_counter()
                    r.run(x)
                    t.append(time.perf_counter() - t0)
        log.info("latency round %d/%d done", rnd + 1, args.rounds)

    # ------------------------------------------------------------------ report
    by = {r.key: r for r in rows}
    med = {(r.key, b): float(np.median(r.lat[b]) * 1e3) for r in rows for b in batches}
    p95 = {(r.key, b): float(np.percentile(r.lat[b], 95) * 1e3) for r in rows for b in batches}
    results = []
    for r in rows:
        acc = stats.accuracy_summary(r.correct)
        paired = stats.paired_test(by[r.parent].correct, r.correct).to_dict() if r.parent else None
        entry = {"key": r.key, "label": r.label, "kind": r.kind, "artifact": str(r.art.path),
                 "sha256": r.art.sha256, "parent": r.parent, "bytes": r.bytes, "params": r.params, "macs": r.macs,
                 "latency_ms": {str(b): {"median": med[(r.key, b)], "p95": p95[(r.key, b)],
                                         "min": float(np.min(r.lat[b]) * 1e3), "n": len(r.lat[b])}
                                for b in batches},
                 "publictest": acc, "paired_vs_parent": paired}
        if r.key == "pruned_int8":
            entry["paired_vs_teacher"] = stats.paired_test(by["teacher_torch"].correct, r.correct).to_dict()
        results.append(entry)
    b1 = batches[0]
    aims = {}
    if "pruned_int8" in by:
        q = next(e for e in results if e["key"] == "pruned_int8")
        aims = {
            "int8_vs_own_fp32_speedup_b1": med[("pruned_onnx", b1)] / med[("pruned_int8", b1)],
            "int8_vs_torch_teacher_speedup_b1": med[("teacher_torch", b1)] / med[("pruned_int8", b1)],
            "int8_vs_own_fp32_speedup_b4": (med[("pruned_onnx", batches[-1])] / med[("pruned_int8", batches[-1])]),
            "int8_vs_torch_teacher_speedup_b4": (med[("teacher_torch", batches[-1])]
                                                 / med[("pruned_int8", batches[-1])]),
            "int8_vs_fp32_parent_drop_pt": -100 * q["paired_vs_parent"]["diff"],
            "int8_vs_teacher_drop_pt": -100 * q["paired_vs_teacher"]["diff"],
            "int8_bytes": q["bytes"],
        }
    load_end = os.getloadavg()
    record = {"load_avg_at_end": load_end, "command": " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]),
              "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), "cpu": hw["cpu"],
              "isa": hw["isa"], "machine": platform.machine(), "pinned_cpus": cpus, "threads": args.threads,
              "load_avg_at_start": load_avg, "runs": args.runs, "rounds": args.rounds, "warmup": args.warmup,
              "n_test": int(len(test)), "data": str(src), "rows": results, "aims": aims,
              "versions": teacher.versions}
    out = Path(args.out)
    write_json_atomic(out.with_suffix(".json"), record)
    write_bytes_atomic(out, render(record, batches).encode())
    print(json.dumps({"report": str(out), "aims": aims}))
    return 0


def render(rec: dict[str, Any], batches: list[int]) -> str:
    def pt(v: float) -> str:
        return f"{100 * v:+.2f}"

    lines = [
        "# Compression benchmark: teacher → pruned → int8 (ONNX Runtime, CPU)", "",
        f"- command: `{rec['command']}`",
        f"- date: {rec['date']}",
        f"- CPU: {rec['cpu']} ({rec['machine']}), ISA flags: {', '.join(rec['isa']) or 'none of avx2/avx512/vnni/amx'}"
        f"; pinned to CPUs {rec['pinned_cpus']}, {rec['threads']} threads (torch.set_num_threads, ORT "
        f"intra_op_num_threads), load average (1/5/15 min) at start {', '.join(f'{x:.2f}' for x in rec['load_avg_at_start'])}"
        f", at end {', '.join(f'{x:.2f}' for x in rec['load_avg_at_end'])} (a load above 2 means other processes shared "
        f"the 2 cores: medians and p95 are then inflated; the minimum is the least disturbed run)",
        f"- latency: {rec['warmup']} warm-up runs, then {rec['runs']} timed runs per model and batch size in "
        f"{rec['rounds']} interleaved rounds; wall time of one forward (torch.inference_mode / InferenceSession.run)",
        f"- accuracy: FER2013 PublicTest, n = {rec['n_test']}, 98 % Wilson CI; paired difference vs the parent row "
        f"with its 98 % CI and the exact McNemar p",
        f"- versions: {', '.join(f'{k} {v}' for k, v in rec['versions'].items())}", "",
    ]
    head = ["model", "kind", "params", "MACs", "size"]
    for b in batches:
        head += [f"b{b} median ms", f"b{b} p95 ms"]
    head += ["min ms (" + "/".join(f"b{b}" for b in batches) + ")", "PublicTest acc [98 % CI]", "Δ vs parent, pt [98 % CI]", "McNemar p"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rec["rows"]:
        a = r["publictest"]
        cells = [r["label"], r["kind"], f"{r['params'] / 1e6:.3f} M" if r["params"] else "–",
                 f"{r['macs'] / 1e6:.1f} M" if r["macs"] else "–", f"{r['bytes'] / 1e6:.2f} MB"]
        for b in batches:
            lat = r["latency_ms"][str(b)]
            cells += [f"{lat['median']:.3f}", f"{lat['p95']:.3f}"]
        cells.append(" / ".join(f"{r['latency_ms'][str(b)]['min']:.3f}" for b in batches))
        cells.append(f"{100 * a['accuracy']:.2f} % [{100 * a['ci98_low']:.2f}, {100 * a['ci98_high']:.2f}]")
        p = r["paired_vs_parent"]
        if p:
            cells += [f"{pt(p['diff'])} [{pt(p['diff_ci98_low'])}, {pt(p['diff_ci98_high'])}] vs {r['parent']}",
                      f"{p['mcnemar_p']:.3g}"]
        else:
            cells += ["(reference)", "–"]
        lines.append("| " + " | ".join(cells) + " |")
    if rec["aims"]:
        a = rec["aims"]
        q = next(r for r in rec["rows"] if r["key"] == "pruned_int8")
        t = q["paired_vs_teacher"]
        lines += ["", "## Against the aims", "",
                  "| aim | measured | met? |", "|---|---|---|",
                  f"| int8 ≥ 3× faster than its own fp32 | b1 {a['int8_vs_own_fp32_speedup_b1']:.2f}×, "
                  f"b{batches[-1]} {a['int8_vs_own_fp32_speedup_b4']:.2f}× | "
                  f"{'yes' if a['int8_vs_own_fp32_speedup_b1'] >= 3 else 'no'} |",
                  f"| int8 ≥ 20× faster than the PyTorch teacher | b1 {a['int8_vs_torch_teacher_speedup_b1']:.1f}×, "
                  f"b{batches[-1]} {a['int8_vs_torch_teacher_speedup_b4']:.1f}× | "
                  f"{'yes' if a['int8_vs_torch_teacher_speedup_b1'] >= 20 else 'no'} |",
                  f"| paired accuracy drop ≤ 0.3 pt (int8 vs its fp32 parent) | {a['int8_vs_fp32_parent_drop_pt']:+.2f}"
                  f" pt (McNemar p {q['paired_vs_parent']['mcnemar_p']:.3g}) | "
                  f"{'yes' if a['int8_vs_fp32_parent_drop_pt'] <= 0.3 else 'no'} |",
                  f"| paired accuracy drop ≤ 0.3 pt (int8 vs the PyTorch teacher) | {a['int8_vs_teacher_drop_pt']:+.2f}"
                  f" pt [98 % CI {-100 * t['diff_ci98_high']:+.2f}, {-100 * t['diff_ci98_low']:+.2f}] "
                  f"(McNemar p {t['mcnemar_p']:.3g}) | {'yes' if a['int8_vs_teacher_drop_pt'] <= 0.3 else 'no'} |",
                  f"| artifact ≤ 5 MB | {a['int8_bytes'] / 1e6:.2f} MB | {'yes' if a['int8_bytes'] <= 5e6 else 'no'} |",
                  ""]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
