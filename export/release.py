"""``nox -s release``: write the release bundle of the best artifact that passed the profile's gate.

``python -m export.release [--report reports/profile/profile.json] [--out models/release/NAME] [--name NAME]
[--artifact NAME_OR_SHA] [--current]`` (``--out`` defaults to ``models/release/<the released artifact's name>``)

``python -m export.release --from-bundle models/release/OLD --crop-margin M [--crop-shift S] --out
models/release/NEW [--current]``: the same model under another crop policy (``export.bundle.recrop``: every file
and measurement carried over, the manifest says what changed); no report is read.

``--current`` then points ``<out's folder>/current`` at the new bundle (atomically, after the bundle loads with the
runtime's own reader), as ``ferry-robot --model models/release/current`` and ``nox -s ship`` expect; the previous
bundles stay where they are for rollback.

Best = the report's ``release_candidate``, which the profile chose among the passing artifacts (``profiles.gate.best``:
highest lower bound of the accuracy CI, then the smallest file, then the fastest batch-1 p95); release reads that
choice rather than re-ranking; a report measured under several TTA modes (``--tta flip,none``) chose the mode too,
and the bundle's manifest carries it. ``--artifact`` picks a passing artifact by name or sha256 prefix instead
(``NAME@MODE`` for one mode). Exits 1 when no artifact passed, 2 on bad input; prints the bundle's path and manifest
summary as JSON on stdout.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

from ferry.config import setup_logging
from ferry_robot.bundle import BundleError
from models.artifact import Artifact, ArtifactError
from models.measurement import Measurement, MeasurementError, ProfileReport

log = logging.getLogger(__name__)
RELEASES = Path("models/release")  # a bundle per release, and the ``current`` link the robot reads


class ReleaseError(ValueError):
    """Nothing can be released from this report (names the report and what to do)."""


def choose(report: ProfileReport, which: str | None = None) -> Measurement:
    """The record to release: the report's ``release_candidate`` or, with ``which`` (a name or sha256 prefix, with
    ``@MODE`` to pick one TTA mode of a report that measured several: ``NAME@none``), that passing record."""
    recs = report.artifacts
    multi = report.several_tta
    if which:
        key, _, mode = which.partition("@")
        hits = [r for r in recs if (r.name == key or r.sha256.startswith(key)) and (not mode or r.tta == mode)]
        if len(hits) != 1:
            raise ReleaseError(f"--artifact {which!r} matches {len(hits)} measured records; "
                               + ("give NAME@MODE; " if multi and len(hits) > 1 else "")
                               + f"records: {[report.label(r) for r in recs]}")
        if not hits[0].passed:
            raise ReleaseError(f"{which}: did not pass the gate: {hits[0].verdict.summary()}")
        return hits[0]
    # the profile chose it (profiles.gate.best: highest CI lower bound, then smallest, then fastest); release only
    # reads that choice, and still refuses it unless its record says it passed
    passing = [r for r in recs if r.passed]
    if not passing:
        lines = [f"{report.label(r)}: {r.verdict.summary()}" for r in recs]
        raise ReleaseError("no artifact passed profile {!r}; nothing to release:\n  ".format(report.profile["name"])
                           + "\n  ".join(lines))
    rc = report.release_candidate
    chosen = [r for r in passing if rc is not None and r.sha256 == rc.sha256 and (rc.tta is None or r.tta == rc.tta)]
    if len(chosen) != 1:
        raise ReleaseError(f"the report's release_candidate {rc and rc.name!r} (tta {rc and rc.tta!r}) is not one of "
                           "its passing records; rerun `nox -s profile`, or pick one with --artifact")
    return chosen[0]


MAX_REPORT_BYTES = 64 << 20


class ReportError(ReleaseError):
    """The --report given is not a profile report (bad input: exit 2)."""


def read_report(path: Path) -> ProfileReport:
    """A profile report (profile.json from ``nox -s profile``): every record parsed, the profile checked for what
    release reads from it."""
    path = Path(path)
    hint = "give the profile.json that `nox -s profile` wrote (reports/profile/profile.json)"
    if not path.is_file() or path.stat().st_size > MAX_REPORT_BYTES:
        raise ReportError(f"{path}: not a regular file of at most {MAX_REPORT_BYTES} bytes; {hint}")
    try:
        data = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise ReportError(f"{path}: not JSON ({type(e).__name__}: {str(e)[:80]}); {hint}") from None
    try:
        report = ProfileReport.from_dict(data, str(path))
    except MeasurementError as e:
        raise ReportError(f"{e}; {hint}") from None
    try:
        ok = (isinstance(report.profile["name"], str)
              and 0 < float(report.profile["accuracy"]["ci_level"]) < 100)  # percent: 95 or 98
    except (KeyError, TypeError, ValueError):
        ok = False
    if not ok:
        raise ReportError(f"{path}: not a profile report (its profile needs a name and accuracy.ci_level); {hint}")
    return report


def release(report_path: Path, out_dir: Path | None, name: str | None = None, which: str | None = None,
            crop: dict[str, Any] | None = None) -> Path:
    """Bundle the chosen artifact into ``out_dir`` (None: ``models/release/<name or the artifact's name>``)."""
    from export.bundle import write_bundle

    report = read_report(report_path)
    if report.embedded_default:
        raise ReleaseError(f"{report_path}: measured on the embedded default (drawn faces), not FER2013; rerun "
                           f"`nox -s profile -- --data DIR` before releasing")
    chosen = choose(report, which)
    out_dir = out_dir or RELEASES / (name or chosen.name)
    art = Artifact.load(chosen.path)  # verifies the file still has the measured sha256
    out = write_bundle(art, chosen, report, out_dir, name, tta=chosen.tta, crop=crop)
    a = chosen.accuracy
    log.info("release: %s (%s, %s, tta %s) -> %s: accuracy %.4f [98%% CI %.4f, %.4f] n=%d, %.3f MB, face p95 %.2f ms",
             chosen.name, chosen.stage, chosen.sha256[:12], chosen.tta, out, a.accuracy, a.ci98_low, a.ci98_high, a.n,
             chosen.size.mb, chosen.latency.face.p95_ms)
    return out


def point_current(bundle: Path) -> Path:
    """Make ``bundle.parent / "current"`` a relative symlink to ``bundle`` (atomic rename), once the bundle loads
    with the robot runtime's reader. Returns the link. A ``current`` that is a real folder is refused."""
    from ferry_robot.bundle import load_bundle

    bundle = Path(bundle)
    load_bundle(str(bundle))  # BundleError: never point the robot's default at a bundle it cannot load
    link = bundle.parent / "current"
    if link.exists() and not link.is_symlink():
        raise ReleaseError(f"{link} is a folder, not a symlink; move it away to let --current point at {bundle.name}")
    tmp = bundle.parent / f".current.{bundle.name}.tmp"
    tmp.unlink(missing_ok=True)
    tmp.symlink_to(bundle.name)
    tmp.replace(link)
    log.info("release: %s -> %s", link, bundle.name)
    return link


CROP_CHOSEN_ON = ("the validation slice of Training pasted into 640x480 frames, YuNet boxes "
                  "(bench_robot.py --crop-policy --select-split val)")


def _recrop_main(args: argparse.Namespace) -> int:
    from export.bundle import recrop

    if args.crop_margin is None or not args.out:
        log.error("release: --from-bundle needs --crop-margin and --out (a new folder; the source bundle is kept)")
        return 2
    crop = {"margin": args.crop_margin, "shift_y": args.crop_shift, "chosen_on": args.crop_chosen_on}
    try:
        out = recrop(Path(args.from_bundle), Path(args.out), crop)
        if args.current:
            point_current(out)
    except (BundleError, ReleaseError) as e:
        log.error("release: %s", e)
        return 2
    log.info("release: %s -> %s: crop margin %+.2f shift %+.2f", args.from_bundle, out, args.crop_margin,
             args.crop_shift)
    print(json.dumps({"bundle": str(out), "from": str(args.from_bundle), "crop": crop}))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ferry-release", description=__doc__.splitlines()[0])
    ap.add_argument("--report", default="reports/profile/profile.json", help="profile.json from profiles.run")
    ap.add_argument("--out", help="bundle folder to write (replaced atomically; default models/release/NAME)")
    ap.add_argument("--name", help="bundle name (default: the artifact's name)")
    ap.add_argument("--artifact", help="release this passing artifact (name or sha256 prefix; NAME@MODE for one TTA "
                    "mode of a report that measured several) instead of the best")
    ap.add_argument("--current", action="store_true", help="point <out's folder>/current at the new bundle")
    ap.add_argument("--crop-margin", type=float, help="the robot's crop margin per side on detector boxes (chosen "
                    "on validation faces: benchmarks/bench_robot.py --crop-policy); recorded in the manifest")
    ap.add_argument("--crop-shift", type=float, default=0.0, help="with --crop-margin: the crop centre's shift down")
    ap.add_argument("--crop-chosen-on", default=CROP_CHOSEN_ON, help="with --crop-margin: the faces the policy was "
                    "chosen on, as the manifest records it")
    ap.add_argument("--from-bundle", metavar="DIR", help="re-crop: a new bundle (--out) of DIR's model under "
                    "--crop-margin / --crop-shift, every measurement carried over; no --report is read")
    args = ap.parse_args(argv)
    setup_logging()
    if args.from_bundle:
        return _recrop_main(args)
    report = Path(args.report)
    if not report.exists():
        log.error("release: %s does not exist; run `nox -s profile` first", report)
        return 2
    try:
        crop = None
        if args.crop_margin is not None:
            crop = {"margin": args.crop_margin, "shift_y": args.crop_shift, "chosen_on": args.crop_chosen_on}
        out = release(report, Path(args.out) if args.out else None, args.name, args.artifact, crop)
        if args.current:
            point_current(out)
    except ReportError as e:
        log.error("release: %s", e)
        return 2
    except ReleaseError as e:
        log.error("release: %s", e)
        return 1
    except (ArtifactError, BundleError) as e:
        log.error("release: %s", e)
        return 2
    m = json.loads((out / "manifest.json").read_text())
    print(json.dumps({"bundle": str(out), "name": m["name"], "sha256": m["model"]["sha256"],
                      "accuracy": m["metrics"]["accuracy"], "ci98": [m["metrics"]["ci98_low"], m["metrics"]["ci98_high"]],
                      "n": m["metrics"]["n"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
