"""The classifier's ONNX Runtime session options on the robot's 2 cores: intra-op threads and spinning.

The profile's face latency is end to end (resize a 96x96 crop, normalise, one ``session.run``, softmax), and its
"model only" figure is ``session.run`` alone on one prepared tensor. On the AVX2 host the end-to-end median was
0.4 ms above model-only for the context int8 (1.34 vs 0.93 ms, ``docs/bench/profile_fast.md``), far more than the
numpy work between the calls costs. One suspect: with ``intra_op_num_threads = 2`` on 2 cores, ONNX Runtime's idle
worker keeps spinning after each run and competes for a core with the Python work (and, in the whole frame, with
OpenCV's detector threads). This script measures, in fresh pinned processes (``profiles.measure``'s latency worker,
as the profile does), each model under each variant:

- ``2`` — 2 intra-op threads, spinning between and after runs (ONNX Runtime's default, ``spin="on"``);
- ``2-run`` — 2 intra-op threads spinning while a run lasts, stopped when it returns
  (``session.force_spinning_stop = 1``, ``spin="run"``);
- ``2-off`` — 2 intra-op threads that never spin (``session.intra_op.allow_spinning = 0``, ``spin="off"``);
- ``1`` — 1 intra-op thread (nothing to spin; OpenCV still has 2).

Rounds interleave the variants (round r runs every model under every variant, in a rotated order), so host drift
hits all alike; figures are medians / p95s of the pooled samples and, per round, the ratio against variant ``2``
(median over rounds). Every run records ``latency.host.other_cpus`` (others' share of the pinned cores).

Run alone on the machine (not beside a training)::

    FER2013_DIR=../shared/data/fer2013 .venv/bin/python benchmarks/bench_ort_threads.py \\
        models/release/current models/release/fer2013_w48p30p25_ens3_context_fast --out docs/bench/ort_threads

A model is an ONNX artifact (with its ``.artifact.json`` beside it) or a release bundle folder. Output: ``OUT.json``
(every figure) and ``OUT.md`` (the table).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

VARIANTS = {"2": {"threads": 2, "spin": "on"}, "2-run": {"threads": 2, "spin": "run"},
            "2-off": {"threads": 2, "spin": "off"}, "1": {"threads": 1, "spin": "on"}}
SERIES = (("face", "face"), ("batch", "frame"), ("model only", "model_only"), ("whole frame", "pipeline_total"),
          ("frame: detect", "pipeline_detect"), ("frame: classify", "pipeline_classify"))


def p50_p95(x: np.ndarray) -> tuple[float, float]:
    """Median and p95 (ms) of one series, as the profile computes them (``ferry.stats.latency_summary``)."""
    from ferry.stats import latency_summary

    s = latency_summary(x)
    return s["median_ms"], s["p95_ms"]


def ratio_to(rounds: list[dict[str, dict[str, float]]], cell: str, base: str, stat: str) -> float:
    """Median over the rounds of ``cell``'s ``stat`` divided by ``base``'s in the same round (each round runs every
    variant back to back, so the ratio cancels the host's drift between rounds); NaN where a round lacks either."""
    rs = [r[cell].get(stat, np.nan) / r[base].get(stat, np.nan) for r in rounds if cell in r and base in r]
    return float(np.nanmedian(rs)) if rs and not np.all(np.isnan(rs)) else float("nan")


def artifact_of(path: Path):
    """The artifact record of an ONNX file (its ``.artifact.json``) or of a release bundle folder
    (``Artifact.from_bundle``: the source artifact's record; the file is the bundle's model)."""
    from models.artifact import Artifact

    if path.is_dir():
        return Artifact.from_bundle(path)
    if path.suffix != ".onnx":
        raise ValueError(f"{path}: not an ONNX model or a release bundle folder (the session options are ONNX "
                         f"Runtime's)")
    return Artifact.load(path)


def main(argv: list[str] | None = None) -> int:
    from ferry.hostinfo import cpu_model_and_flags, isa
    from models.artifact import ArtifactError
    from profiles import measure as meas
    from profiles.profile import load_profile

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+", type=Path,
                    help="ONNX artifacts (each with its .artifact.json) or release bundle folders")
    ap.add_argument("--tta", default="none", choices=("none", "flip", "tencrop"), help="views per face (as the robot)")
    ap.add_argument("--profile", default="profiles/tiago_pp_crowd.toml", help="robot profile (cores, frame)")
    ap.add_argument("--data", type=Path, default=os.environ.get("FER2013_DIR"),
                    help="FER2013 folder: the whole frame's faces (default $FER2013_DIR; none: noise crops)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma list of {list(VARIANTS)}")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--runs", type=int, default=400, help="face runs per round (batch and frames: --frames)")
    ap.add_argument("--frames", type=int, default=120, help="batch-N and whole-frame runs per round")
    ap.add_argument("--out", type=Path, required=True, help="OUT.json and OUT.md are written")
    a = ap.parse_args(argv)

    variants = [v.strip() for v in a.variants.split(",") if v.strip()]
    bad = [v for v in variants if v not in VARIANTS]
    if bad or not variants:
        ap.error(f"--variants: unknown {bad}; choose from {list(VARIANTS)}")
    if a.runs < 20 or a.frames < 20:
        ap.error(f"--runs {a.runs} / --frames {a.frames}: a p95 needs at least 20 timings per round")
    if a.data is not None and not Path(a.data).is_dir():
        ap.error(f"--data {a.data}: not a folder (the FER2013 folder with test/, or leave it out for noise crops)")
    arts = []
    for m in a.models:
        try:
            arts.append(artifact_of(m))
        except (ArtifactError, ValueError) as e:  # BundleError is a ValueError
            ap.error(str(e))
    if len({art.name for art in arts}) < len(arts):
        ap.error("two of the models have the same artifact name; pass each once")
    prof = load_profile(a.profile)
    ms = prof.measure
    prof = dataclasses.replace(prof, measure=dataclasses.replace(
        ms, runs=max(a.runs, ms.min_runs), runs_frame=max(a.frames, ms.min_runs), max_seconds=max(ms.max_seconds, 60)),
        frame=dataclasses.replace(prof.frame, frames=a.frames))
    samples: dict[tuple[str, str], dict[str, list[np.ndarray]]] = {}
    rounds: list[dict[str, dict[str, float]]] = []
    others: dict[tuple[str, str], list[float]] = {}
    from tqdm import tqdm

    jobs = [(r, art, v) for r in range(a.rounds) for i, art in enumerate(arts)
            for v in variants[(r + i) % len(variants):] + variants[:(r + i) % len(variants)]]
    with tempfile.TemporaryDirectory(prefix="ort_threads-") as tmp:
        for r, art, v in tqdm(jobs, desc="ort threads", unit="run", file=sys.stderr):
            work = Path(tmp) / f"r{r}-{v}"
            rec = meas.measure_latency(art, prof, a.data, work, a.tta, **VARIANTS[v])
            with np.load(rec.latency.timings) as z:
                got = {key: np.asarray(z[key]) for _, key in SERIES if key in z.files}
            s = samples.setdefault((art.name, v), {})
            for key, x in got.items():
                s.setdefault(key, []).append(x)
            if rec.latency.host.other_cpus is not None:
                others.setdefault((art.name, v), []).append(rec.latency.host.other_cpus)
            while len(rounds) <= r:
                rounds.append({})
            cell = rounds[r][f"{art.name}|{v}"] = {}
            for key, x in got.items():
                if len(x):
                    cell[key], cell[f"{key}_p95"] = p50_p95(x)
    cpu, flags = cpu_model_and_flags()
    table = []
    for art in arts:
        for v in variants:
            pooled = {k: np.concatenate(x) for k, x in samples[(art.name, v)].items()}
            row = {"model": art.name, "variant": v, **VARIANTS[v],
                   "other_cpus_max": max(others.get((art.name, v), [0]))}
            for label, key in SERIES:
                x = pooled.get(key, np.zeros(0))
                if not len(x):
                    row[key] = {"n": 0, "p50_ms": float("nan"), "p95_ms": float("nan")}
                    continue
                p50, p95 = p50_p95(x)
                row[key] = {"n": int(len(x)), "p50_ms": p50, "p95_ms": p95}
                if v != "2" and "2" in variants:
                    cell, base = f"{art.name}|{v}", f"{art.name}|2"
                    row[key]["ratio_p50_vs_2"] = ratio_to(rounds, cell, base, key)
                    row[key]["ratio_p95_vs_2"] = ratio_to(rounds, cell, base, f"{key}_p95")
            table.append(row)
    out = {"format": "ferry.ort_threads/1", "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
           "command": " ".join([Path(sys.argv[0]).name] + (argv if argv is not None else sys.argv[1:])),
           "host": {"cpu": cpu, "isa": isa(flags), "cpus": os.cpu_count()}, "profile": prof.name,
           "tta": a.tta, "faces": prof.frame.faces, "detector": prof.frame.detector,
           "detect_width": prof.frame.detect_width,
           "rounds": a.rounds, "runs": a.runs, "frames": a.frames, "rows": table, "per_round": rounds}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps(out, indent=1) + "\n")
    lines = [f"# ONNX Runtime threads and spinning — {out['created']}", "",
             f"Command: `{out['command']}`  ", f"Host: {cpu}, ISA {', '.join(out['host']['isa'])}, processes pinned to "
             f"{prof.cpu.cores} cores; profile `{prof.name}`: {prof.frame.faces} faces per whole frame "
             f"({prof.frame.detector} @ {prof.frame.detect_width}), batch of {prof.latency.faces_per_frame}; "
             f"TTA {a.tta}; {a.rounds} interleaved rounds of {a.runs} face / {a.frames} batch and frame runs.", "",
             "p50 / p95 ms of the pooled samples; (×) = median over rounds of the ratio to variant `2`.", "",
             "| model | variant | " + " | ".join(label for label, _ in SERIES) + " | others' CPUs (max) |",
             "|---|---|" + "---|" * len(SERIES) + "---|"]
    for row in table:
        cells = []
        for _, key in SERIES:
            c = row[key]
            if not c["n"]:
                cells.append("—")
                continue
            txt = f"{c['p50_ms']:.2f} / {c['p95_ms']:.2f}"
            if c.get("ratio_p50_vs_2") is not None:
                txt += f" ({c['ratio_p50_vs_2']:.2f}× / {c['ratio_p95_vs_2']:.2f}×)"
            cells.append(txt)
        lines.append(f"| `{row['model']}` | {row['variant']} | " + " | ".join(cells)
                     + f" | {row['other_cpus_max']:.2f} |")
    md = "\n".join(lines) + "\n"
    a.out.with_suffix(".md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
