"""``nox -s profile``: measure artifacts against a robot profile, gate them, write the report.

``python -m profiles.run [ARTIFACTS...] --profile profiles/tiago_pp.toml --data DIR --out reports/profile``

ARTIFACTS are artifact files, their ``.artifact.json`` records or release bundle folders (``models/release/current``;
measured under ``--tta`` like any artifact) (default: every record under ``artifacts/``).
``--tta flip,none`` measures each under each mode (one record per artifact and mode), and the gate chooses among
them: a profile with a tight budget (``profiles/tiago_pp_crowd.toml``: 8 faces at 30 Hz) can take a cheaper mode.
Teachers and parents named in their lineage are looked up under ``--search`` (default ``artifacts/``) and measured
too, so each artifact gets its paired comparison. Exits 1 when no artifact passes (the reasons go to stderr), 2 on
bad input. ``--rounds K`` times the artifacts in K interleaved rounds, so figures that are compared with each
other carry the same host drift. Writes ``OUT/profile.json`` (every figure), ``OUT/profile.md`` and the plots.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import logging
import sys
from pathlib import Path

from ferry.config import ConfigError, setup_logging
from ferry.data import resolve_data_dir
from ferry.io import sha256_file, write_json_atomic
from models.artifact import DATA_STAGES, RECORD_SUFFIX, Artifact, ArtifactError
from models.measurement import Host, Measurement, Paired, ProfileReport, ReleaseCandidate
from profiles import gate as gating
from profiles import measure as meas
from profiles.profile import RobotProfile, load_profile

log = logging.getLogger(__name__)


def discover(roots: list[Path]) -> list[Artifact]:
    """Every loadable artifact under ``roots`` (sha256-verified), sorted by path; broken ones are logged. A root is
    a record, a folder searched for records, or a release bundle folder (``Artifact.from_bundle``)."""
    out, seen = [], set()
    for root in roots:
        bundle = root.is_dir() and (root / "manifest.json").is_file()
        recs = [root] if root.is_file() or bundle else sorted(root.rglob("*" + RECORD_SUFFIX))
        for rec in recs:
            try:
                art = Artifact.from_bundle(rec) if bundle else Artifact.load(rec)
            except ArtifactError as e:
                log.warning("profile: skipping %s", e)
                continue
            if art.stage not in DATA_STAGES and art.sha256 not in seen:
                seen.add(art.sha256)
                out.append(art)
    return out


def teacher_of(art: Artifact) -> str | None:
    """sha256 of the nearest teacher in the lineage (None for a teacher itself or a lineage without one)."""
    for entry in reversed(art.lineage):
        if entry.get("stage") == "teacher":
            return entry["sha256"]
    return None


def with_references(arts: list[Artifact], index: list[Artifact]) -> list[Artifact]:
    """``arts`` plus the teachers and parents their lineage names that ``index`` holds (references first)."""
    by_sha = {a.sha256: a for a in index}
    chosen = {a.sha256: a for a in arts}
    extra = {}
    for a in arts:
        for sha in (teacher_of(a), a.parent_sha256):
            if sha and sha not in chosen and sha in by_sha:
                extra[sha] = by_sha[sha]
    return list(extra.values()) + arts


def parse_tta(text: str) -> tuple[str, ...]:
    """``--tta``: one mode or a comma list (``flip,none``), each one of ``ferry_robot.tta.MODES``; ValueError names
    the bad one."""
    from ferry_robot.tta import MODES

    modes = tuple(dict.fromkeys(t.strip() for t in text.split(",") if t.strip()))
    bad = [t for t in modes if t not in MODES]
    if bad or not modes:
        raise ValueError(f"--tta {text!r}: {', '.join(map(repr, bad)) or 'nothing'} is not a test-time augmentation; "
                         f"give one of {', '.join(MODES)} or a comma list of them (e.g. flip,none)")
    return modes


def profile_artifacts(arts: list[Artifact], profile: RobotProfile, data_dir: Path | None, out_dir: Path,
                      profile_path: Path | None = None, command: str | None = None,
                      tta: str | tuple[str, ...] = "none", embedded: bool = False,
                      rounds: int = 1) -> ProfileReport:
    """Measure, pair and gate every artifact under every TTA mode in ``tta``; returns the report (also written as
    OUT/profile.json).

    Each (artifact, mode) is one record: the robot runs a model under one mode, and a slower mode is another
    setting of the same file, so the gate can choose a cheaper mode where a profile's budget excludes the better
    one. Pairs (teacher, parent) are taken under the same mode. Every latency is measured before any accuracy
    pass, so no timing follows minutes of a torch teacher's full-load evaluation. ``rounds`` > 1 times the records
    in that many interleaved rounds (``profiles.measure.measure_interleaved``), so records that are compared with
    each other (two graphs near a latency limit) carry the same drift; 1 times each record in one series."""
    from tqdm import tqdm

    modes = parse_tta(tta) if isinstance(tta, str) else tuple(tta)
    work = out_dir / "work"
    arts = sorted(arts, key=lambda a: (len(a.lineage), a.name))  # teachers first, then their descendants
    jobs = [(a, m) for a in arts for m in modes]
    measured: dict[tuple[str, str], Measurement] = {}
    timed = meas.measure_interleaved(jobs, profile, data_dir, work, rounds, progress=True)
    for (art, mode), r in zip(jobs, timed):
        if isinstance(r, meas.MeasureError):  # one broken artifact must not hide the others' figures
            log.error("profile: %s (tta %s): %s", art.name, mode, r)
            r = meas.failed_record(art, str(r), mode)
        measured[art.sha256, mode] = r
    if data_dir is not None:
        for art, mode in tqdm(jobs, desc="profile: accuracy", unit="run", file=sys.stderr):
            r = measured[art.sha256, mode]
            if r.error is not None:
                continue
            try:
                measured[art.sha256, mode] = meas.add_accuracy(r, art, profile, data_dir, work)
            except meas.MeasureError as e:
                log.error("profile: %s (tta %s): %s", art.name, mode, e)
                measured[art.sha256, mode] = meas.failed_record(art, str(e), mode)
    for r in measured.values():
        if r.error is None:
            meas.log_measurement(r)
    records = []
    for art, mode in jobs:
        r = measured[art.sha256, mode]
        t_sha, p_sha = teacher_of(art), art.parent_sha256
        pairs = {}
        for label, sha in (("teacher", t_sha), ("parent", p_sha)):
            ref = measured.get((sha, mode)) if sha else None
            if ref is not None and ref.preds and r.preds:
                pairs[label] = Paired(name=ref.name, stage=ref.stage, sha256=sha, **meas.paired(ref.preds, r.preds))
        v = gating.gate(r, profile, pairs.get("teacher"), pairs.get("parent"), teacher_expected=t_sha is not None,
                        parent_expected=p_sha is not None and profile.accuracy.max_drop_vs_parent is not None
                        and (p_sha, mode) in measured, embedded=embedded)
        records.append(dataclasses.replace(r, vs_teacher=pairs.get("teacher"), vs_parent=pairs.get("parent"),
                                           verdict=v))
        log.info("gate: %s%s: %s", r.name, "" if len(modes) == 1 else f" (tta {mode})", v.summary())
        for w in v.warnings:
            log.warning("gate: %s: %s", r.name, w)
    from profiles.report import pareto

    records = pareto(records)
    chosen = gating.best(records, profile.accuracy.ci_level)
    report = ProfileReport(
        created=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        profile={"name": profile.name, "file": str(profile_path) if profile_path else None,
                 "sha256": sha256_file(profile_path) if profile_path else None, **profile.to_dict()},
        data=str(data_dir) if data_dir else None,
        embedded_default=embedded,
        host=Host.from_dict(meas.host_info(profile.cpu.cores), "this host"),
        command=command,
        tta=",".join(modes),
        artifacts=records,
        release_candidate=None if chosen is None else ReleaseCandidate(chosen.name, chosen.sha256, chosen.path,
                                                                       chosen.tta),
    )
    write_json_atomic(out_dir / "profile.json", report.to_dict())
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ferry-profile", description=__doc__.splitlines()[0])
    ap.add_argument("artifacts", nargs="*", help="artifact files, .artifact.json records or release bundle folders "
                                                 "(default: all under --search)")
    ap.add_argument("--profile", default="profiles/tiago_pp.toml", help="robot profile TOML")
    ap.add_argument("--data", help="FER2013 folder with test/<class>/*.jpg (default: $FER2013_DIR)")
    ap.add_argument("--out", default="reports/profile", help="report folder")
    ap.add_argument("--search", default="artifacts", help="where to find teachers/parents and default artifacts")
    ap.add_argument("--no-references", action="store_true", help="measure only the named artifacts")
    ap.add_argument("--publish", metavar="DIR", help="also copy profile.md and the PNGs to DIR (e.g. docs/bench)")
    ap.add_argument("--tta", default="none", help="measure every artifact as the robot runs it under this "
                    "test-time augmentation (none, flip, tencrop; accuracy and latency), or under each of a comma "
                    "list (flip,none): every mode is then its own record, and the gate chooses the artifact and "
                    "the mode; the release manifest carries the chosen mode")
    ap.add_argument("--rounds", type=int, default=1, help="time the artifacts in this many interleaved rounds: "
                    "each round times every artifact (and mode) once in turn, in a fresh process, with 1/ROUNDS of "
                    "the profile's runs, and the rounds' samples are pooled, so drift on a shared host falls on all "
                    "alike (to compare graphs near a latency limit on a shared host, 20: 5 did not spread this project's "
                    "EPYC's drift, BENCHMARKS); default 1: one series each")
    ap.add_argument("--peers", metavar="FILE", help="bench_peers.py --json-out file: the peer's rows in the report")
    args = ap.parse_args(argv)
    setup_logging()
    try:
        modes = parse_tta(args.tta)
        if args.rounds < 1:
            raise ValueError(f"--rounds {args.rounds}: give a whole number >= 1 (1 = one series per artifact)")
        profile = load_profile(args.profile)
        data_dir = resolve_data_dir(args.data)
        embedded = data_dir is None
        if embedded:  # the chain's own data on a fresh clone: measured, gated on the machine's checks only
            from ferry import synthetic

            data_dir = synthetic.ensure_default()
        search = Path(args.search)
        index = discover([search]) if search.exists() else []
        arts = discover([Path(p) if p.endswith(RECORD_SUFFIX) or Path(p).is_dir() else Path(p + RECORD_SUFFIX)
                         for p in args.artifacts]) if args.artifacts else index
    except (ConfigError, ArtifactError, ValueError) as e:
        log.error("%s", e)
        return 2
    if not arts:
        log.error("profile: no artifacts (looked under %s); run the pipeline first or name artifact files", search)
        return 2
    if embedded:
        log.warning("profile: no dataset (--data / FER2013_DIR): measuring on the EMBEDDED DEFAULT %s — its "
                    "accuracy says nothing about real faces and is not gated", data_dir)
    if not args.no_references:
        arts = with_references(arts, index)
    out = Path(args.out)
    import shlex

    command = "python -m profiles.run " + " ".join(shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
    report = profile_artifacts(arts, profile, data_dir, out, Path(args.profile), command, modes, embedded,
                                args.rounds)
    from profiles.report import write_report

    paths = write_report(report, out, args.peers)
    if args.publish:
        import shutil

        pub = Path(args.publish)
        pub.mkdir(parents=True, exist_ok=True)
        for p in paths.values():
            shutil.copyfile(p, pub / p.name)
        log.info("profile: published %s to %s", ", ".join(p.name for p in paths.values()), pub)
    passed = [report.label(r) for r in report.artifacts if r.passed]
    log.info("profile: %d/%d artifacts pass %s; report %s", len(passed), len(report.artifacts), profile.name,
             paths["markdown"])
    rc = report.release_candidate
    print(json.dumps({"report": str(out / "profile.json"), "markdown": str(paths["markdown"]), "passed": passed,
                      "release_candidate": None if rc is None else rc.to_dict(), "embedded_default": embedded}))
    if rc is not None:
        log.info("profile: would ship %s (%s, tta %s)%s", rc.name, rc.path, rc.tta,
                 " — measured on the EMBEDDED DEFAULT: run with --data FER2013 before releasing" if embedded else "")
    if not passed:
        log.error("%s", gating.GateError(profile.name, [r.verdict for r in report.artifacts]))
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
