"""``nox -s profile``: measure artifacts against a robot profile, gate them, write the report.

``python -m profiles.run [ARTIFACTS...] --profile profiles/tiago_pp.toml --data DIR --out reports/profile``

ARTIFACTS are artifact files or their ``.artifact.json`` records (default: every record under ``artifacts/``).
Teachers and parents named in their lineage are looked up under ``--search`` (default ``artifacts/``) and measured
too, so each artifact gets its paired comparison. Exits 1 when no artifact passes (the reasons go to stderr), 2 on
bad input. Writes ``OUT/profile.json`` (every figure), ``OUT/profile.md`` and the plots.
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
from models.artifact import RECORD_SUFFIX, Artifact, ArtifactError
from models.measurement import Host, Paired, ProfileReport, ReleaseCandidate
from profiles import gate as gating
from profiles import measure as meas
from profiles.profile import RobotProfile, load_profile

log = logging.getLogger(__name__)


def discover(roots: list[Path]) -> list[Artifact]:
    """Every loadable artifact record under ``roots`` (sha256-verified), sorted by path; broken ones are logged."""
    out, seen = [], set()
    for root in roots:
        recs = [root] if root.is_file() else sorted(root.rglob("*" + RECORD_SUFFIX))
        for rec in recs:
            try:
                art = Artifact.load(rec)
            except ArtifactError as e:
                log.warning("profile: skipping %s", e)
                continue
            if art.sha256 not in seen:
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


def profile_artifacts(arts: list[Artifact], profile: RobotProfile, data_dir: Path | None, out_dir: Path,
                      profile_path: Path | None = None, command: str | None = None,
                      tta: str = "none", embedded: bool = False) -> ProfileReport:
    """Measure, pair and gate every artifact; returns the report (also written as OUT/profile.json)."""
    from tqdm import tqdm

    work = out_dir / "work"
    arts = sorted(arts, key=lambda a: (len(a.lineage), a.name))  # teachers first, then their descendants
    measured = []
    for art in tqdm(arts, desc="profile", unit="artifact", file=sys.stderr):
        try:
            measured.append(meas.measure(art, profile, data_dir, work, tta))
        except meas.MeasureError as e:  # one broken artifact must not hide the others' figures
            log.error("profile: %s: %s", art.name, e)
            measured.append(meas.failed_record(art, str(e)))
    by_sha = {r.sha256: r for r in measured}
    records = []
    for r in measured:
        a = next(x for x in arts if x.sha256 == r.sha256)
        t_sha, p_sha = teacher_of(a), a.parent_sha256
        pairs = {}
        for label, sha in (("teacher", t_sha), ("parent", p_sha)):
            ref = by_sha.get(sha) if sha else None
            if ref is not None and ref.preds and r.preds:
                pairs[label] = Paired(name=ref.name, stage=ref.stage, sha256=sha, **meas.paired(ref.preds, r.preds))
        v = gating.gate(r, profile, pairs.get("teacher"), pairs.get("parent"), teacher_expected=t_sha is not None,
                        parent_expected=p_sha is not None and profile.accuracy.max_drop_vs_parent is not None
                        and p_sha in by_sha, embedded=embedded)
        records.append(dataclasses.replace(r, vs_teacher=pairs.get("teacher"), vs_parent=pairs.get("parent"),
                                           verdict=v))
        log.info("gate: %s: %s", r.name, v.summary())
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
        tta=tta,
        artifacts=records,
        release_candidate=None if chosen is None else ReleaseCandidate(chosen.name, chosen.sha256, chosen.path),
    )
    write_json_atomic(out_dir / "profile.json", report.to_dict())
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ferry-profile", description=__doc__.splitlines()[0])
    ap.add_argument("artifacts", nargs="*", help="artifact files or .artifact.json records (default: all under "
                                                 "--search)")
    ap.add_argument("--profile", default="profiles/tiago_pp.toml", help="robot profile TOML")
    ap.add_argument("--data", help="FER2013 folder with test/<class>/*.jpg (default: $FER2013_DIR)")
    ap.add_argument("--out", default="reports/profile", help="report folder")
    ap.add_argument("--search", default="artifacts", help="where to find teachers/parents and default artifacts")
    ap.add_argument("--no-references", action="store_true", help="measure only the named artifacts")
    ap.add_argument("--publish", metavar="DIR", help="also copy profile.md and the PNGs to DIR (e.g. docs/bench)")
    ap.add_argument("--tta", default="none", choices=["none", "flip", "tencrop"],
                    help="measure every artifact as the robot runs it under this test-time augmentation (accuracy "
                         "and latency); the release manifest then carries it")
    ap.add_argument("--peers", metavar="FILE", help="bench_peers.py --json-out file: the peer's rows in the report")
    args = ap.parse_args(argv)
    setup_logging()
    try:
        profile = load_profile(args.profile)
        data_dir = resolve_data_dir(args.data)
        embedded = data_dir is None
        if embedded:  # the chain's own data on a fresh clone: measured, gated on the machine's checks only
            from ferry import synthetic

            data_dir = synthetic.ensure_default()
        search = Path(args.search)
        index = discover([search]) if search.exists() else []
        arts = discover([Path(p) if p.endswith(RECORD_SUFFIX) else Path(p + RECORD_SUFFIX) for p in args.artifacts]) \
            if args.artifacts else index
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
    report = profile_artifacts(arts, profile, data_dir, out, Path(args.profile), command, args.tta, embedded)
    from profiles.report import write_report

    paths = write_report(report, out, args.peers)
    if args.publish:
        import shutil

        pub = Path(args.publish)
        pub.mkdir(parents=True, exist_ok=True)
        for p in paths.values():
            shutil.copyfile(p, pub / p.name)
        log.info("profile: published %s to %s", ", ".join(p.name for p in paths.values()), pub)
    passed = [r.name for r in report.artifacts if r.passed]
    log.info("profile: %d/%d artifacts pass %s; report %s", len(passed), len(report.artifacts), profile.name,
             paths["markdown"])
    rc = report.release_candidate
    print(json.dumps({"report": str(out / "profile.json"), "markdown": str(paths["markdown"]), "passed": passed,
                      "release_candidate": None if rc is None else rc.to_dict(), "embedded_default": embedded}))
    if rc is not None:
        log.info("profile: would ship %s (%s)%s", rc.name, rc.path,
                 " — measured on the EMBEDDED DEFAULT: run with --data FER2013 before releasing" if embedded else "")
    if not passed:
        log.error("%s", gating.GateError(profile.name, [r.verdict for r in report.artifacts]))
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
