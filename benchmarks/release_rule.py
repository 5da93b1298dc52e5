"""Apply a release rule written before the run ended: a candidate bundle replaces ``current`` only if it is ahead on
the robot's crops of faces no stage trained on, not behind on plain crops by more than one standard error, and
through every gate it must pass.

python benchmarks/release_rule.py --bundle models/release/NEW --robot docs/bench/robot_NEW.json \
    --val-record STUDENT.safetensors.artifact.json --val-against REFERENCE.safetensors.artifact.json \
    [--val-se 0.009] [--gate reports/x/profile_flip/profile.json] [--gate reports/x/crowd/profile.json@flip ...] \
    [--md-out docs/bench/release_rule_NEW.md] [--json-out F] [--promote]

The conditions (BENCHMARKS.md, "Frame context around the robot's crops" and "The long KD schedule"):
(a) robot crops: ``bench_robot.py --crop-policy --select-split val --against <the current release's JSON>`` run on the
    candidate bundle; on the selection split's found faces, each bundle at the crop policy its own selection faces
    chose, the candidate's paired difference against the current release is above 0 (a point estimate: the rule
    breaks a tie in the candidate's favour only when it is ahead at all). The JSON must have been measured on this
    bundle's model and against the release ``current`` points at now.
(b) validation accuracy on plain FER2013 crops: the candidate student's best ``val_acc`` (its checkpoint record) is no
    more than ``--val-se`` below the reference student's (a pruned student's: its last prune step's recovery).
(c) every ``--gate`` report (profile.json; ``@MODE`` for one TTA mode of a run over several) has a passing record of
    the bundle's model file (same sha256).
Every condition is printed with what was observed and its limit, all of them, passing or not. Exit 0 when the rule
holds (with ``--promote``: ``current`` now points at the bundle), 1 when it does not (``current`` untouched), 2 on
bad input. PublicTest is never read here: it is reported, not chosen on.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from export.release import ReleaseError, point_current, read_report  # noqa: E402
from ferry.io import write_bytes_atomic, write_json_atomic  # noqa: E402
from models.measurement import Check  # noqa: E402

VAL_SE = 0.009  # one standard error of a validation accuracy near 0.70 on 2,834 faces: sqrt(.7 * .3 / 2834)


class RuleInputError(ValueError):
    """An input the rule cannot read or that does not belong to this comparison (exit 2)."""


def _json(path: Path, what: str) -> Dict[str, Any]:
    try:
        d = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise RuleInputError(f"{path}: no such file ({what})") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise RuleInputError(f"{path}: not JSON ({type(e).__name__}); give {what}") from None
    if not isinstance(d, dict):
        raise RuleInputError(f"{path}: not a JSON object; give {what}")
    return d


def manifest(bundle: Path) -> Dict[str, Any]:
    return _json(Path(bundle) / "manifest.json", "a release bundle's manifest (models/release/NAME)")


def robot_check(robot: Dict[str, Any], path: str, model: str, current_model: str) -> Check:
    """(a): the candidate's paired difference at each bundle's chosen policy on the selection faces, above 0."""
    cp = robot.get("crop_policy") or {}
    against = cp.get("against") or {}
    chosen = (against.get("select") or {}).get("chosen")
    if not chosen:
        raise RuleInputError(f"{path}: no crop_policy.against.select.chosen; run bench_robot.py --crop-policy "
                             "--select-split val --against <the current release's --json-out> on the candidate")
    if robot.get("crop_model_name") != model:
        raise RuleInputError(f"{path}: measured on {robot.get('crop_model_name')!r}, not the candidate bundle's "
                             f"model {model!r}; rerun bench_robot.py --model <the candidate bundle>")
    if against.get("model") != current_model:
        raise RuleInputError(f"{path}: compared against {against.get('model')!r}, but current is {current_model!r}; "
                             "rerun with --against the current release's bench_robot JSON")
    lo, hi = chosen["delta_ci98"]
    split = against["select"].get("split", "val")
    return Check(f"robot crops ({split}: {against['select'].get('n')} found faces, each at its chosen policy: new "
                 f"{chosen['margin']:+.2f}/{chosen['shift_y']:+.2f}, current {chosen['margin_old']:+.2f}/"
                 f"{chosen['shift_y_old']:+.2f}; {chosen['acc_new']:.4f} vs {chosen['acc_old']:.4f}, 98% CI "
                 f"[{lo:+.4f}, {hi:+.4f}], McNemar p={chosen['mcnemar_p']:.3g}): new - current",
                 round(float(chosen["delta"]), 6), 0.0, "", float(chosen["delta"]) > 0,
                 "not ahead on the robot's crops: keep the current release")


def _best_val(rec: Dict[str, Any], path: str) -> Tuple[float, str]:
    """The record's best validation accuracy and where it was reached. A distilled student's record has it at the
    top (``metrics.val_acc``, ``best_epoch``); a pruned one's final model is its last step's recovery, so it is that
    step's (``metrics.steps[-1]``)."""
    m = rec.get("metrics") or {}
    if m.get("unfinished"):
        raise RuleInputError(f"{path}: the record of an unfinished run's state; give the finished student's record")
    v, where = m.get("val_acc"), f"epoch {m.get('best_epoch')}"
    if v is None and m.get("steps"):
        last = m["steps"][-1]
        v, where = last.get("val_acc"), f"prune step {len(m['steps'])}, epoch {last.get('best_epoch')}"
    if not isinstance(v, (int, float)):
        raise RuleInputError(f"{path}: no metrics.val_acc (nor a last prune step's); give a student checkpoint's "
                             ".artifact.json (the distill and prune stages write it beside the .safetensors)")
    return float(v), where


def val_check(cand: Dict[str, Any], cand_path: str, ref: Dict[str, Any], ref_path: str, se: float) -> Check:
    """(b): the candidate's best validation accuracy no more than ``se`` below the reference's."""
    (a, where), (b, _) = _best_val(cand, cand_path), _best_val(ref, ref_path)
    return Check(f"best validation accuracy, plain FER2013 crops ({cand.get('name')} @ {where} "
                 f"vs {ref.get('name')} {b:.4f}, less one SE {se:g})",
                 round(a, 6), round(b - se, 6), "", a >= b - se - 1e-12,
                 "more than one standard error behind on validation: keep the current release")


def gate_check(spec: str, sha256: str) -> Check:
    """(c): the report has a passing record of this model file (in the given TTA mode)."""
    path, _, mode = spec.partition("@")
    try:
        report = read_report(Path(path))
    except ReleaseError as e:
        raise RuleInputError(str(e)) from None
    recs = [r for r in report.artifacts if r.sha256 == sha256 and (not mode or r.tta == mode)]
    name = report.profile.get("name")
    if not recs:
        raise RuleInputError(f"{path}: no record of the bundle's model (sha256 {sha256[:12]}"
                             + (f", tta {mode}" if mode else "") + "); profile the candidate's int8 artifact")
    ok = [r for r in recs if r.passed]
    seen = ", ".join(f"{r.tta}: {'pass' if r.passed else r.verdict.summary()[:160]}" for r in recs)
    return Check(f"gate {name} ({path}{'@' + mode if mode else ''}; {seen})", len(ok), 1, "passing record(s)",
                 bool(ok), "fix what the gate lists, or keep the current release")


def decide(bundle: Path, robot_path: Path, val_record: Path, val_against: Path, gates: List[str],
           se: float = VAL_SE) -> Dict[str, Any]:
    """Every condition of the rule for ``bundle`` (nothing is changed here)."""
    man = manifest(bundle)
    cur_link = Path(bundle).parent / "current"
    if not cur_link.exists():
        raise RuleInputError(f"{cur_link}: no current release to compare with; a first release needs no rule "
                             "(nox -s release -- --current)")
    current = cur_link.resolve()
    if current == Path(bundle).resolve():
        raise RuleInputError(f"{cur_link} already points at {Path(bundle).name}; the rule compares a candidate with "
                             "the release it would replace")
    cur_model = manifest(current)["name"]
    checks = [robot_check(_json(robot_path, "bench_robot.py --json-out of the candidate"), str(robot_path),
                          man["name"], cur_model),
              val_check(_json(val_record, "the candidate student's record"), str(val_record),
                        _json(val_against, "the reference student's record"), str(val_against), se)]
    checks += [gate_check(g, man["model"]["sha256"]) for g in gates]
    return {"date": datetime.date.today().isoformat(), "command": "python " + " ".join(sys.argv),
            "bundle": str(bundle), "model": man["name"], "current": current and current.name,
            "current_model": cur_model, "holds": all(c.ok for c in checks), "checks": [c.to_dict() for c in checks]}


def markdown(res: Dict[str, Any]) -> str:
    lines = [f"# Release rule: `{res['model']}` against current `{res['current_model']}` — {res['date']}", "",
             f"Command: `{res['command']}`", "",
             "| condition | observed | limit | holds |", "|---|---|---|---|"]
    for c in map(Check.from_dict, res["checks"]):
        u = f" {c.unit}" if c.unit else ""
        fmt = "{:+.4f}" if c.check.startswith("robot") else "{:.4f}"  # a difference is signed, an accuracy not
        obs, lim = (fmt.format(v) if isinstance(v, float) else str(v) for v in (c.observed, c.limit))
        lines.append(f"| {c.check} | {obs}{u} | {lim}{u} | {'yes' if c.ok else '**no**'} |")
    verdict = ("**The rule holds**: `{}` may replace `{}`." if res["holds"] else
               "**The rule does not hold**: `current` stays `{1}`.").format(Path(res["bundle"]).name, res["current"])
    if res.get("promoted"):
        verdict += " `current` now points at it."
    return "\n".join(lines + ["", verdict, ""])


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", required=True, help="the candidate release bundle (models/release/NAME)")
    ap.add_argument("--robot", required=True, help="bench_robot.py --json-out of the candidate, run with "
                    "--crop-policy --select-split val --against <the current release's JSON>")
    ap.add_argument("--val-record", required=True, help="the candidate student checkpoint's .artifact.json")
    ap.add_argument("--val-against", required=True, help="the reference student checkpoint's .artifact.json")
    ap.add_argument("--val-se", type=float, default=VAL_SE, help="allowed validation shortfall (default %(default)s)")
    ap.add_argument("--gate", action="append", default=[], help="profile.json[@MODE] the candidate must pass")
    ap.add_argument("--md-out", help="write the table here")
    ap.add_argument("--json-out", help="write the conditions here")
    ap.add_argument("--promote", action="store_true", help="when the rule holds, point current at the bundle")
    args = ap.parse_args(argv)
    try:
        res = decide(Path(args.bundle), Path(args.robot), Path(args.val_record), Path(args.val_against), args.gate,
                     args.val_se)
        if res["holds"] and args.promote:
            point_current(Path(args.bundle))
            res["promoted"] = True
    except (RuleInputError, ReleaseError) as e:
        print(f"release_rule: {e}", file=sys.stderr)
        return 2
    md = markdown(res)
    if args.md_out:
        write_bytes_atomic(Path(args.md_out), md.encode())
    if args.json_out:
        write_json_atomic(Path(args.json_out), res)
    print(md)
    return 0 if res["holds"] else 1


if __name__ == "__main__":
    sys.exit(main())
