"""The profile report: a Markdown table in the layout of the paper's Table 1, plots, and the Pareto frontier.

``write_report(report, out_dir, peers=None)`` writes ``profile.md``, ``accuracy_vs_size.png`` (accuracy with 98 %
CI error bars against file size, log scale, Pareto frontier marked), ``accuracy_vs_latency.png`` and
``confusion.png`` (row-normalised confusion matrix per artifact). The JSON with every figure is written by
:mod:`profiles.run`.

Table 1 lists, top to bottom: the paper's rows as quoted figures (:data:`PAPER_TABLE1`, marked "quoted, not
measured here": no CI, latency or gate), ferry's measured artifacts, then the peers measured by
``benchmarks/bench_peers.py`` when its ``--json-out`` file (format ``ferry.peers/1``) is given as ``peers``. The
accuracy-vs-size plot shows all three kinds, each with its own marker; quoted points carry no error bar.

Re-render a report with the peers beside it: ``python -m profiles.report OUT/profile.json --peers PEERS.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ferry.io import atomic_path, write_bytes_atomic
from models.measurement import Measurement, ProfileReport

log = logging.getLogger(__name__)

QUOTED = "quoted, not measured here"
PEERS_FORMAT = "ferry.peers/1"


@dataclass(frozen=True)
class QuotedRow:
    """A figure quoted from a publication: accuracy (fraction) and file size (MB as the source states it)."""
    name: str
    accuracy: float
    size_mb: float
    source: str = "the paper's Table 1 (FER2013 PublicTest)"


# The paper's Table 1, as quoted in issue 10; not reproduced here (no CI, latency or host is given for them).
PAPER_TABLE1 = (
    QuotedRow("MobileNet", 0.6611, 14.5),
    QuotedRow("EfficientNetV2-B0", 0.7000, 139.0),
    QuotedRow("ConvNeXt-XLarge", 0.7227, 3900.0),
)


# ---------------------------------------------------------------------------------------------------------- peers
def load_peers(src: str | Path | dict[str, Any] | None) -> dict[str, Any] | None:
    """A ``benchmarks/bench_peers.py --json-out`` record (path or dict), checked; None passes through.

    Raises ValueError naming every missing field, so a wrong file fails before any plot is drawn."""
    if src is None:
        return None
    where = "peers record"
    if not isinstance(src, dict):
        where = str(src)
        try:
            src = json.loads(Path(src).read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"{where}: cannot read the peers JSON ({e}); write it with benchmarks/bench_peers.py "
                             f"--json-out FILE") from e
    problems = []
    if src.get("format") != PEERS_FORMAT:
        problems.append(f"format is {src.get('format')!r}, expected {PEERS_FORMAT!r}")
    rows = src.get("peers")
    if not isinstance(rows, list) or not rows:
        problems.append("no 'peers' rows")
        rows = []
    for i, r in enumerate(rows):
        for key in ("name", "accuracy", "size"):
            if key not in r:
                problems.append(f"peers[{i}] has no {key!r}")
        a = r.get("accuracy") or {}
        for key in ("n", "accuracy", "ci98_low", "ci98_high", "ci95_low", "ci95_high"):
            if key not in a:
                problems.append(f"peers[{i}].accuracy has no {key!r}")
    if problems:
        raise ValueError(f"{where}: not a bench_peers record: " + "; ".join(problems))
    return src


def _peer_rows(peers: dict[str, Any] | None) -> list[dict[str, Any]]:
    return list(peers["peers"]) if peers else []


def _peer_name(r: dict[str, Any], peers: dict[str, Any]) -> str:
    sub = peers.get("subset")
    return r["name"] + (f" (subset n={r['accuracy']['n']})" if sub else "")


# ---------------------------------------------------------------------------------------------------------- pareto
def _objectives(r: Measurement, level: int = 98) -> tuple[float, float, float] | None:
    if r.accuracy is None or r.latency is None:
        return None
    return (r.accuracy.ci(level)[0], r.size.mb, r.latency.face.p95_ms)


def pareto(records: list[Measurement], level: int = 98) -> list[Measurement]:
    """The records, each with ``pareto`` set: True when no other record is at least as good on accuracy CI lower
    bound (higher), file size and batch-1 p95 latency (lower) and strictly better on one."""
    pts = [_objectives(r, level) for r in records]

    def dominates(q: tuple[float, float, float], p: tuple[float, float, float]) -> bool:
        return q[0] >= p[0] and q[1] <= p[1] and q[2] <= p[2] and (q[0] > p[0] or q[1] < p[1] or q[2] < p[2])

    return [dataclasses.replace(r, pareto=p is not None and not any(
        q is not None and j != i and dominates(q, p) for j, q in enumerate(pts)))
        for i, (r, p) in enumerate(zip(records, pts))]


# ---------------------------------------------------------------------------------------------------------- table
def _f(v: Any, fmt: str, none: str = "—") -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return none
    return format(v, fmt)


def _si(n: Any) -> str:
    if n is None:
        return "—"
    n = float(n)
    for unit, d in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if n >= d:
            return f"{n / d:.2f}{unit}"
    return f"{n:.0f}"


def _shown(report: ProfileReport, r: Measurement) -> str:
    """A record's name in the tables; with the TTA mode when the run measured several (each mode is a record)."""
    return f"`{r.name}`" + (f" @ {r.tta}" if report.several_tta else "")


def table(report: ProfileReport, peers: dict[str, Any] | None = None,
          quoted: tuple[QuotedRow, ...] = PAPER_TABLE1) -> str:
    """Table 1: quoted rows (marked), then ferry's measured artifacts, then the measured peers."""
    level = report.profile["accuracy"]["ci_level"]
    n_faces = report.profile["latency"]["faces_per_frame"]
    head = ["Model", "Stage", "Accuracy", f"{level}% CI (Wilson)", f"{level}% CI (normal)",
            f"Δ vs teacher [{level}% CI], McNemar p", "Size MB (MiB)", "Params", "MACs", "Face p50 / p95 / p99 ms",
            f"Frame ({n_faces} faces) p95 ms", "Peak RSS MB", "Pareto", "Verdict"]
    rows = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for q in quoted:
        rows.append("| " + " | ".join([
            f"{q.name} †", "paper", f"{q.accuracy:.4f}", "—", "—", "—", f"{q.size_mb:,.1f} (as quoted)", "—", "—",
            "—", "—", "—", "", f"*{QUOTED}*"]) + " |")
    for r in report.artifacts:
        a, t, L, v = r.accuracy, r.vs_teacher, r.latency, r.verdict
        f, fr = (None, None) if L is None else (L.face, L.frame)
        ci, nci = (a.ci(level), a.normal_ci(level)) if a else (None, None)
        verdict = "**pass**" if v.passed else f"fail ({len(v.violations)})"
        rows.append("| " + " | ".join([
            _shown(report, r), r.stage, _f(a and a.accuracy, ".4f"),
            f"[{_f(ci[0], '.4f')}, {_f(ci[1], '.4f')}]" if a else "—",
            f"[{_f(nci[0], '.4f')}, {_f(nci[1], '.4f')}]" if a else "—",
            (f"{t.diff:+.4f} [{t.ci(level)[0]:+.4f}, {t.ci(level)[1]:+.4f}], p={t.mcnemar_p:.2g}") if t
            else ("reference" if r.stage == "teacher" else "—"),
            f"{r.size.mb:.3f} ({r.size.mib:.3f})", _si(r.params), _si(r.macs),
            f"{_f(f and f.median_ms, '.2f')} / {_f(f and f.p95_ms, '.2f')} / {_f(f and f.p99_ms, '.2f')}",
            _f(fr and fr.p95_ms, ".2f"), _f(r.rss_peak_mb, ".0f"), "★" if r.pareto else "", verdict]) + " |")
    for r in _peer_rows(peers):
        a = r["accuracy"]
        L = r.get("latency") or {}
        f, fr = L.get("face") or {}, L.get("frame") or {}
        v = r.get("vs_ferry")
        rows.append("| " + " | ".join([
            _peer_name(r, peers), "peer", _f(a.get("accuracy"), ".4f"),
            f"[{_f(a.get(f'ci{level}_low'), '.4f')}, {_f(a.get(f'ci{level}_high'), '.4f')}]",
            f"[{_f(a.get(f'normal_ci{level}_low'), '.4f')}, {_f(a.get(f'normal_ci{level}_high'), '.4f')}]",
            (f"ferry `{v['name']}` − peer: {v['diff']:+.4f} [{v[f'diff_ci{level}_low']:+.4f}, "
             f"{v[f'diff_ci{level}_high']:+.4f}], p={v['mcnemar_p']:.2g}") if v else "—",
            f"{r['size']['mb']:.3f} ({r['size']['mib']:.3f})", _si(r.get("params")), _si(r.get("macs")),
            f"{_f(f.get('median_ms'), '.2f')} / {_f(f.get('p95_ms'), '.2f')} / {_f(f.get('p99_ms'), '.2f')}",
            _f(fr.get("p95_ms"), ".2f"), "—", "", "not gated (peer)"]) + " |")
    return "\n".join(rows)


def _peers_notes(report: ProfileReport, peers: dict[str, Any] | None, level: int) -> list[str]:
    """What the quoted and peer rows are, where they came from, and whether they share the artifacts' data."""
    lines = [f"† {QUOTED}: figures from the paper's Table 1 (FER2013 PublicTest) as quoted; no CI, latency, RSS or "
             f"gate for them, and their sizes are the paper's MB."]
    if not peers:
        return lines + ["Peers: none given (run `benchmarks/bench_peers.py --json-out FILE` and pass it as "
                        "`--peers FILE` to `python -m profiles.report`)."]
    host = peers.get("host") or {}
    ls = peers.get("latency_settings") or {}
    r0 = peers["peers"][0]
    src = r0.get("source") or {}
    lines.append(
        f"Peer rows: measured here by `benchmarks/bench_peers.py` ({peers.get('created')}), `{src.get('package')}` "
        f"{src.get('version') or '(unknown version)'} `{src.get('file')}` (sha256 {str(src.get('sha256'))[:12]}) "
        f"ported to ONNX; size = the weights file as shipped ({r0['size']['mb']:.2f} MB; the ONNX port is "
        f"{(r0.get('onnx_size') or {}).get('mb', float('nan')):.2f} MB); accuracy on `{peers.get('data')}` "
        f"n={r0['accuracy']['n']}, {level}% Wilson CI; latency end to end (preprocessing of a "
        f"{ls.get('crop_size', '?')}-px crop + onnxruntime) in the benchmark's own process on {host.get('cpu')}, "
        f"ISA {', '.join(host.get('isa') or []) or '-'}, {peers.get('cores')} pinned cores, load average "
        f"{host.get('loadavg_1m')}; the Δ column is ferry − peer on the same images, matched by key.")
    if peers.get("subset"):
        lines.append(f"**The peer rows are from a subset** ({peers['subset']['limit']} of {peers['subset']['of']} "
                     f"images): rerun bench_peers without --limit for the figures to compare.")
    hashes = {r.accuracy.data_hash for r in report.artifacts if r.accuracy is not None}
    if peers.get("data_hash") and hashes and peers["data_hash"] not in hashes:
        lines.append(f"**Warning:** the peers were measured on data {peers['data_hash'][:12]}, the artifacts on "
                     f"{', '.join(sorted(h[:12] for h in hashes))}: the rows are not on the same images.")
    return lines


def markdown(report: ProfileReport, plots: dict[str, str], peers: dict[str, Any] | None = None) -> str:
    p = report.profile
    level = p["accuracy"]["ci_level"]
    host = report.host
    spins = sorted({str(r.latency.runtime["spin"]) for r in report.artifacts
                    if r.latency is not None and "spin" in r.latency.runtime})  # ONNX Runtime's idle workers
    spin = f", idle workers spin `{'/'.join(spins)}`" if spins else ""
    lines = [
        f"# Profile `{p['name']}` — {report.created}",
        "",
        f"Command: `{report.command}`  ",
        f"Data: `{report.data}` (test split: PublicTest, the `test/` images with that file prefix)  ",
        f"Host: {host.cpu}{f' ({host.cpu_id})' if host.cpu_id else ''}, ISA {', '.join(host.isa) or '-'}, "
        f"{host.cpu_count} CPUs; measurements pinned to "
        f"{p['cpu']['cores']} core(s) with `intra_op_num_threads={p['cpu']['cores']}`{spin}  ",
        f"Target: {p['cpu']['model']}; ISA assumed {p['cpu']['isa_required']}, absent {p['cpu']['isa_absent']}; "
        f"verify on the robot with `{p['cpu']['verify']}`",
        "",
        f"Limits: model files ≤ {p['budget']['model_file_mb']} MB incl. {p['budget']['detector_files_mb']} MB of "
        f"detector files; peak RSS ≤ {p['budget']['ram_mb']} MB; face p95 ≤ {p['latency']['face_p95_ms']} ms; frame "
        f"({p['latency']['faces_per_frame']} faces) p95 ≤ {p['latency']['frame_p95_ms']} ms; "
        + (f"whole frame ({p['frame']['faces']} faces, {p['frame']['detector']}) p95 ≤ "
           f"{1000 / p['frame']['rate_hz']:.1f} ms; " if (p.get("frame") or {}).get("rate_hz") else "")
        + f"accuracy {level}% "
        f"Wilson lower bound ≥ {p['accuracy']['floor']}; paired drop vs teacher ({level}% upper bound) ≤ "
        f"{p['accuracy']['max_drop_vs_teacher']}; vs parent ≤ {p['accuracy']['max_drop_vs_parent']}; per-class recall "
        f"({p['accuracy']['recall_bound']}) ≥ {p['accuracy']['recall_floor']}.",
        "",
        "Latency: end to end per call (preprocessing of a "
        f"{p['measure']['crop_size']}×{p['measure']['crop_size']} crop + inference), median/p95/p99 over the runs "
        "after warm-up; size MB = 10^6 bytes, MiB = 2^20 bytes; ★ = on the Pareto frontier of accuracy lower bound "
        "(higher), size and face p95 (lower).",
        "",
        table(report, peers),
        "",
        *(x for line in _peers_notes(report, peers, level) for x in (line, "")),
    ]
    rc = report.release_candidate
    lines += [f"Release candidate (highest CI lower bound, then smallest, then fastest): "
              f"`{rc.name}` ({rc.sha256[:12]})" + (f", TTA {rc.tta}" if rc.tta and report.several_tta else "")
              if rc else "Release candidate: none — no artifact passes.", ""]
    rounds = max((r.latency.rounds or 1 for r in report.artifacts if r.latency is not None), default=1)
    lines += ["## Latency detail", ""]
    if rounds > 1:
        lines += [f"Timed in {rounds} interleaved rounds: each round timed every record once in turn, in a fresh "
                  "process, and a record's figures pool its rounds, so host drift falls on all records alike. "
                  "\"round medians\" is the range of its per-round face medians: the drift the pooling spread. "
                  "The order-statistic CI of the p95 treats every run as independent; \"p95 CI over rounds\" "
                  "resamples whole rounds (a cluster bootstrap), so it holds the drift between rounds too.", ""]
    lines += ["| Model | face runs | face p95 95% CI ms | model-only p95 ms | frame runs | load s | other processes' "
              "CPUs / load avg (1 min) |" + (" round medians ms | face p95 CI over rounds ms |" if rounds > 1 else ""),
              "|---|---|---|---|---|---|---|" + ("---|---|" if rounds > 1 else "")]
    for r in report.artifacts:
        L = r.latency
        if L is None:
            lines.append(f"| {_shown(report, r)} | not measured: {(r.error or '?').splitlines()[0][:120]} | | | | | |"
                         + (" | |" if rounds > 1 else ""))
            continue
        mo, rm, f = L.face_model_only, L.round_face_median_ms, L.face
        by_round = ""
        if rounds > 1:
            by_round = (f" {min(rm):.2f}–{max(rm):.2f} ({len(rm)}) |" if rm else " – |") + (
                f" [{f.p95_round_ci95_low_ms:.2f}, {f.p95_round_ci95_high_ms:.2f}] |"
                if f.p95_round_ci95_low_ms is not None else " – |")
        lines.append(f"| {_shown(report, r)} | {f.runs} | [{f.p95_ci95_low_ms:.2f}, {f.p95_ci95_high_ms:.2f}] "
                     f"| {_f(mo and mo.p95_ms, '.2f')} | {L.frame.runs} | {L.load_s:.2f} | "
                     f"{_f(L.host.other_cpus, '.2f')} / {L.host.loadavg_1m} |" + by_round)
    fs = p.get("frame") or {}
    if fs.get("rate_hz"):
        w, h = fs["size"]
        lines += ["", f"## Whole frame ({w}×{h}, {fs['faces']} faces, target {fs['rate_hz']:g} Hz = "
                      f"{1000 / fs['rate_hz']:.1f} ms at p95)", "",
                  "The runtime's own `Pipeline` on frames composed from test faces: detect on every frame, crop, "
                  "classify the faces as one batch (with the artifact's TTA), track, draw the overlay. Faces the "
                  "detector misses are classified from their pasted boxes, so each frame classifies the same number.",
                  "", "| Model | detector @ width | faces found / frame | detect p95 ms | classify p95 ms | "
                  "draw p95 ms | total median ms | total p95 ms |", "|---|---|---|---|---|---|---|---|"]
        for r in report.artifacts:
            pl = r.latency and r.latency.pipeline
            if not pl:
                continue
            lines.append(f"| {_shown(report, r)} | {pl.detector} @ {pl.detect_width or w} | "
                         f"{pl.detected_mean:.2f} of {pl.faces} | {pl.detect.p95_ms:.2f} | "
                         f"{pl.classify.p95_ms:.2f} | {pl.render.p95_ms:.2f} | "
                         f"{pl.total.median_ms:.2f} | {pl.total.p95_ms:.2f} |")
    lines += ["", f"## Per-class recall ({level}% Wilson CI, n per class)", ""]
    measured = [r for r in report.artifacts if r.accuracy is not None]
    if measured:
        labels = list(measured[0].accuracy.per_class)
        lines += ["| Model | macro-F1 | " + " | ".join(labels) + " |", "|---|---|" + "---|" * len(labels)]
        for r in measured:
            cells = [f"{c.recall:.3f} [{c.ci_low:.2f}, {c.ci_high:.2f}] n={c.n}" for c in r.accuracy.per_class.values()]
            lines.append(f"| {_shown(report, r)} | {r.accuracy.macro_f1:.4f} | " + " | ".join(cells) + " |")
        for r in _peer_rows(peers):
            a = r["accuracy"]
            if "per_class" not in a:
                continue
            cells = [f"{c['recall']:.3f} [{c['ci_low']:.2f}, {c['ci_high']:.2f}] n={c['n']}"
                     for c in a["per_class"].values()]
            lines.append(f"| {_peer_name(r, peers)} (peer) | {a['macro_f1']:.4f} | " + " | ".join(cells) + " |")
    lines += ["", "## Paired comparisons (exact McNemar on discordant pairs; Wald CI of the paired difference)", "",
              "| Model | vs | n | ref only right | model only right | Δ accuracy | 95% CI | 98% CI | McNemar p |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in report.artifacts:
        for what, t in (("teacher", r.vs_teacher), ("parent", r.vs_parent)):
            if t:
                lines.append(f"| {_shown(report, r)} | {what} `{t.name}` | {t.n} | {t.a_only} | {t.b_only} "
                             f"| {t.diff:+.4f} | [{t.diff_ci95_low:+.4f}, {t.diff_ci95_high:+.4f}] | "
                             f"[{t.diff_ci98_low:+.4f}, {t.diff_ci98_high:+.4f}] | {t.mcnemar_p:.3g} |")
    for r in _peer_rows(peers):
        t = r.get("vs_ferry")
        if t:
            lines.append(f"| `{t['name']}` | peer {_peer_name(r, peers)} | {t['n']} | {t['a_only']} | {t['b_only']} "
                         f"| {t['diff']:+.4f} | [{t['diff_ci95_low']:+.4f}, {t['diff_ci95_high']:+.4f}] | "
                         f"[{t['diff_ci98_low']:+.4f}, {t['diff_ci98_high']:+.4f}] | {t['mcnemar_p']:.3g} |")
    lines += ["", "## Gate", ""]
    for r in report.artifacts:
        v = r.verdict
        lines.append(f"- {_shown(report, r)} ({r.sha256[:12]}): **{'pass' if v.passed else 'fail'}**")
        for c in v.violations:
            u = f" {c.unit}" if c.unit else ""
            lines.append(f"  - {c.check}: observed {c.observed}{u}, limit {c.limit}{u} — {c.suggestion}")
        for w in v.warnings:
            lines.append(f"  - warning: {w}")
    lines += ["", "## Plots", ""] + [f"![{k}]({Path(v).name})" for k, v in plots.items()] + [""]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------- plots
def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=130, bbox_inches="tight")


def _x(r: Measurement | dict[str, Any], xkey: str) -> float | None:
    """``xkey`` of a measurement or of a peer row (a bench_peers dict)."""
    if isinstance(r, dict):
        face = (r.get("latency") or {}).get("face")
        size, macs, p95 = r["size"]["mb"], r.get("macs"), face["p95_ms"] if face else None
    else:
        size, macs, p95 = r.size.mb, r.macs, r.latency.face.p95_ms if r.latency else None
    return {"size": size, "macs": macs / 1e6 if macs else None, "latency": p95}[xkey]


def _short(name: str, width: int = 38) -> str:
    """A name for the key panel: long names keep their end (".framed.int8" tells siblings apart), not their start."""
    return name if len(name) <= width else "…" + name[-(width - 1):]


def _scatter(report: ProfileReport, xkey: str, xlabel: str, path: Path, log_x: bool,
             peers: dict[str, Any] | None = None, quoted: tuple[QuotedRow, ...] = ()) -> None:
    """Accuracy [CI] against ``xkey`` ("size", "latency" or "macs"). Points carry numbers, and a key beside the
    axes names them, so that artifacts close together (1-10 MB holds most of them) never overprint."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    prof = report.profile
    level = prof["accuracy"]["ci_level"]
    floor = prof["accuracy"]["floor"]
    recs = [r for r in report.artifacts if r.accuracy and r.latency and _x(r, xkey) is not None]
    n_lines = len(recs) + len(_peer_rows(peers)) + (len(quoted) if xkey == "size" else 0)
    fig, (ax, key) = plt.subplots(1, 2, figsize=(13, max(5.0, 0.8 + 0.17 * n_lines)),
                                  gridspec_kw={"width_ratios": [3.0, 2.0]})
    key.axis("off")
    lines: list[tuple[str, str]] = []

    marks: dict[tuple[float, float], list[tuple[str, float, float, str]]] = {}

    def mark(label: str, x: float, y: float, color: str) -> None:  # points that coincide share one label "2,3"
        spot = (round(math.log10(x), 2) if log_x and x > 0 else round(x, 3), round(y, 3))
        marks.setdefault(spot, []).append((label, x, y, color))

    for i, r in enumerate(recs, 1):
        a = r.accuracy
        lo, hi = a.ci(level)
        x = _x(r, xkey)
        ax.errorbar([x], [a.accuracy], yerr=[[a.accuracy - lo], [hi - a.accuracy]],
                    fmt="*" if r.pareto else "o", ms=13 if r.pareto else 7, capsize=4,
                    color="tab:green" if r.passed else "tab:red", ecolor="0.3", zorder=3)
        mark(str(i), x, a.accuracy, "black")
        lines.append((f"{i:>2} {_short(report.label(r, ' @'))} ({r.stage}) {a.accuracy * 100:.2f} %, {x:.3g}"
                      f"{' ★' if r.pareto else ''}", "black"))
    first = True
    for j, r in enumerate(_peer_rows(peers), 1):  # measured here: CI error bars, blue squares
        a = r["accuracy"]
        x = _x(r, xkey)
        if x is None:
            continue
        ax.errorbar([x], [a["accuracy"]], yerr=[[a["accuracy"] - a[f"ci{level}_low"]],
                                                [a[f"ci{level}_high"] - a["accuracy"]]],
                    fmt="s", ms=7, capsize=4, color="tab:blue", ecolor="0.3", zorder=3,
                    label="peer, measured here" if first else None)
        first = False
        mark(f"P{j}", x, a["accuracy"], "tab:blue")
        lines.append((f"P{j} {_short(_peer_name(r, peers))} (peer) {a['accuracy'] * 100:.2f} %, {x:.3g}",
                      "tab:blue"))
    first = True
    for j, q in enumerate(quoted if xkey == "size" else (), 1):  # quoted: hollow grey diamonds, no error bars
        ax.plot([q.size_mb], [q.accuracy], "D", ms=8, mfc="none", mec="0.35", mew=1.4, zorder=3,
                label=f"paper's Table 1 ({QUOTED})" if first else None)
        first = False
        mark(f"Q{j}", q.size_mb, q.accuracy, "0.35")
        lines.append((f"Q{j} {_short(q.name)} (quoted) {q.accuracy * 100:.2f} %", "0.35"))
    front = sorted((r for r in recs if r.pareto), key=lambda r: _x(r, xkey))
    if len(front) > 1:
        ax.plot([_x(r, xkey) for r in front], [r.accuracy.ci(level)[0] for r in front], "--",
                color="tab:blue", lw=1, label=f"Pareto frontier ({level}% lower bound)")
    ax.axhline(floor, color="tab:orange", ls=":", label=f"floor on the {level}% lower bound ({floor})")
    if xkey == "size":
        ax.axvline(prof["budget"]["model_file_mb"] - prof["budget"]["detector_files_mb"],
                   color="tab:purple", ls=":", label="file budget")
    elif xkey == "latency":
        ax.axvline(prof["latency"]["face_p95_ms"], color="tab:purple", ls=":", label="face p95 budget")
    if log_x:
        ax.set_xscale("log")
    n = recs[0].accuracy.n if recs else 0
    ax.set_xlabel(xlabel)
    ax.set_ylabel(f"accuracy (n={n}), {level}% Wilson CI")
    kinds = " · blue ■ peer" if peers else ""
    kinds += " · ◇ quoted" if quoted and xkey == "size" else ""
    ax.set_title(f"profile {prof['name']}: ★ Pareto, green pass / red fail{kinds}", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="lower right")
    for group in marks.values():
        _, x, y, color = group[0]
        ax.annotate(",".join(g[0] for g in group), (x, y), textcoords="offset points", xytext=(5, 5), fontsize=7,
                    color=color, fontweight="bold")
    step = min(0.045, 0.95 / max(1, len(lines)))
    for k, (text, color) in enumerate(lines):
        key.text(0.0, 1.0 - k * step, text, transform=key.transAxes, va="top", ha="left", fontsize=6.8,
                 family="monospace", color=color)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def confusion_plot(report: ProfileReport, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = [r for r in report.artifacts if r.accuracy]
    if not recs:
        return
    cols = min(3, len(recs))
    rows = math.ceil(len(recs) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 4.4 * rows), squeeze=False)
    for ax in axes.ravel()[len(recs):]:
        ax.axis("off")
    for ax, r in zip(axes.ravel(), recs):
        cm = np.asarray(r.accuracy.confusion, dtype=float)
        labels = r.accuracy.labels
        norm = cm / np.maximum(cm.sum(1, keepdims=True), 1)
        ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
        for i in range(cm.shape[0]):
            for j in range(cm.shape[1]):
                ax.text(j, i, f"{int(cm[i, j])}", ha="center", va="center", fontsize=6.5,
                        color="white" if norm[i, j] > 0.5 else "black")
        ax.set_xticks(range(len(labels)), labels, rotation=45, ha="right", fontsize=7)
        ax.set_yticks(range(len(labels)), [f"{lab} ({int(cm[i].sum())})" for i, lab in enumerate(labels)],
                      fontsize=7)
        ax.set_xlabel("predicted", fontsize=8)
        ax.set_ylabel("true (n)", fontsize=8)
        ax.set_title(f"{report.label(r, ' @ ')} ({r.stage})\nacc {r.accuracy.accuracy:.4f}", fontsize=8)
    fig.suptitle("Confusion matrices (counts; colour = row-normalised recall)", fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def write_report(report: ProfileReport, out_dir: str | Path,
                 peers: str | Path | dict[str, Any] | None = None) -> dict[str, Path]:
    """Write profile.md and the plots; ``peers``: a bench_peers JSON (path or dict) whose rows join Table 1."""
    peers = load_peers(peers)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    plots = {"accuracy vs size": out_dir / "accuracy_vs_size.png",
             "accuracy vs latency": out_dir / "accuracy_vs_latency.png",
             "accuracy vs MACs": out_dir / "accuracy_vs_macs.png",
             "confusion matrices": out_dir / "confusion.png"}
    _scatter(report, "size", "model file size (MB, log scale)", plots["accuracy vs size"], log_x=True, peers=peers,
             quoted=PAPER_TABLE1)
    _scatter(report, "latency", "latency per face, batch 1, p95 (ms, log scale)", plots["accuracy vs latency"],
             log_x=True, peers=peers)
    _scatter(report, "macs", "multiply-accumulates per view (M, log scale)", plots["accuracy vs MACs"], log_x=True,
             peers=peers)
    confusion_plot(report, plots["confusion matrices"])
    plots = {k: str(v) for k, v in plots.items() if v.exists()}
    md = out_dir / "profile.md"
    write_bytes_atomic(md, markdown(report, plots, peers).encode())
    return {"markdown": md, **{k: Path(v) for k, v in plots.items()}}


def main(argv: list[str] | None = None) -> int:
    """Re-render a profile report from its profile.json, optionally with the peers beside it."""
    ap = argparse.ArgumentParser(prog="ferry-report", description=main.__doc__)
    ap.add_argument("profile_json", help="profile.json written by python -m profiles.run")
    ap.add_argument("--peers", metavar="FILE", help="benchmarks/bench_peers.py --json-out file")
    ap.add_argument("--out", metavar="DIR", help="report folder (default: the folder of profile_json)")
    args = ap.parse_args(argv)
    from ferry.config import setup_logging

    setup_logging()
    try:
        report = ProfileReport.from_dict(json.loads(Path(args.profile_json).read_text()), args.profile_json)
        paths = write_report(report, args.out or Path(args.profile_json).parent, args.peers)
    except (OSError, ValueError, KeyError) as e:
        log.error("report: %s: %s", args.profile_json, e)
        return 2
    log.info("report: %s", paths["markdown"])
    print(json.dumps({k: str(v) for k, v in paths.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
