"""The release rule written before a run ends: each condition is checked against what was measured, every failing one
is reported, inputs that belong to another comparison are refused, and ``current`` moves only when all hold."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from benchmarks import release_rule as rule
from profile_fixtures import RECORDED_REPORT

REPO = Path(__file__).resolve().parents[2]

PASSING = "12650e4aaff1"  # the recorded report's int8 record, which passed tiago_pp under flip
FAILING = "33a5965ad677"  # its torch teacher, which failed


def _sha(prefix: str) -> str:
    recs = json.loads(RECORDED_REPORT.read_text())["artifacts"]
    return next(r["sha256"] for r in recs if r["sha256"].startswith(prefix))


def _bundle(root: Path, name: str, model: str, sha: str) -> Path:
    b = root / name
    b.mkdir(parents=True)
    (b / "manifest.json").write_text(json.dumps({"name": model, "model": {"sha256": sha}}))
    return b


def _robot(path: Path, model: str, against: str, delta: float) -> Path:
    chosen = {"crop": "chosen", "margin": 0.0, "shift_y": 0.0, "margin_old": -0.05, "shift_y_old": 0.05,
              "acc_new": 0.70 + delta, "acc_old": 0.70, "delta": delta, "delta_ci98": [delta - 0.03, delta + 0.03],
              "mcnemar_p": 0.5}
    path.write_text(json.dumps({"crop_model_name": model, "crop_policy": {
        "against": {"model": against, "select": {"split": "val", "n": 556, "rows": [], "chosen": chosen}}}}))
    return path


def _record(path: Path, name: str, val: float, **extra) -> Path:
    path.write_text(json.dumps({"name": name, "metrics": {"val_acc": val, "best_epoch": 30, **extra}}))
    return path


@pytest.fixture
def world(tmp_path: Path):
    rel = tmp_path / "release"
    cur = _bundle(rel, "old", "old.int8", "0" * 64)
    (rel / "current").symlink_to(cur.name)
    new = _bundle(rel, "new", "new.int8", _sha(PASSING))
    gate = tmp_path / "profile.json"
    shutil.copy(RECORDED_REPORT, gate)
    return {"tmp": tmp_path, "rel": rel, "new": new, "gate": str(gate),
            "ref": _record(tmp_path / "ref.json", "old", 0.7001)}


def _decide(w, delta=0.004, val=0.6950, gates=None, model="new.int8", against="old.int8"):
    robot = _robot(w["tmp"] / "robot.json", model, against, delta)
    cand = _record(w["tmp"] / "cand.json", "new", val)
    return rule.decide(w["new"], robot, cand, w["ref"], [w["gate"]] if gates is None else gates)


def test_the_rule_holds_when_ahead_on_robot_crops_within_one_se_and_through_the_gate(world) -> None:
    res = _decide(world)
    assert res["holds"] and res["current"] == "old" and res["current_model"] == "old.int8"
    assert [c["ok"] for c in res["checks"]] == [True, True, True]
    assert res["checks"][1]["limit"] == pytest.approx(0.7001 - rule.VAL_SE)
    assert "**The rule holds**" in rule.markdown(res)


@pytest.mark.parametrize("delta,val,failing", [(0.0, 0.6950, [0]),        # a tie is not ahead
                                               (-0.01, 0.6950, [0]),
                                               (0.004, 0.6900, [1]),      # 1.01 pt behind: more than one SE
                                               (-0.01, 0.6800, [0, 1])])  # both fail and both are listed
def test_each_failing_condition_is_listed(world, delta, val, failing) -> None:
    res = _decide(world, delta=delta, val=val)
    assert not res["holds"]
    assert [i for i, c in enumerate(res["checks"]) if not c["ok"]] == failing
    md = rule.markdown(res)
    assert "does not hold" in md and md.count("**no**") == len(failing)


def test_a_gate_the_model_failed_or_never_saw(world) -> None:
    world["new"].joinpath("manifest.json").write_text(json.dumps({"name": "new.int8",
                                                                  "model": {"sha256": _sha(FAILING)}}))
    res = _decide(world)
    assert not res["holds"] and not res["checks"][2]["ok"] and "fail" in res["checks"][2]["check"]
    with pytest.raises(rule.RuleInputError, match="tta none"):  # the report measured flip only
        _decide(world, gates=[world["gate"] + "@none"])


@pytest.mark.parametrize("kw,match", [({"model": "other.int8"}, "not the candidate bundle's model"),
                                      ({"against": "older.int8"}, "but current is 'old.int8'")])
def test_robot_figures_of_another_comparison_are_refused(world, kw, match) -> None:
    with pytest.raises(rule.RuleInputError, match=match):
        _decide(world, **kw)


def test_there_must_be_a_current_release_other_than_the_candidate(world) -> None:
    link = world["rel"] / "current"
    link.unlink()
    with pytest.raises(rule.RuleInputError, match="no current release"):
        _decide(world)
    link.symlink_to("new")
    with pytest.raises(rule.RuleInputError, match="already points at new"):
        _decide(world)


def test_a_pruned_students_validation_is_its_last_steps(world) -> None:
    """A prune stage's record keeps validation per step; its final model is the last step's recovery, so (b) reads
    that one, and names it."""
    robot = _robot(world["tmp"] / "robot.json", "new.int8", "old.int8", 0.004)
    steps = [{"step": 1, "val_acc": 0.7040, "best_epoch": 5}, {"step": 2, "val_acc": 0.6850, "best_epoch": 3}]
    cand = world["tmp"] / "pruned.json"
    cand.write_text(json.dumps({"name": "new.pruned30", "metrics": {"params": 1, "steps": steps}}))
    res = rule.decide(world["new"], robot, cand, world["ref"], [world["gate"]])
    b = res["checks"][1]
    assert b["observed"] == pytest.approx(0.6850) and not b["ok"] and not res["holds"]
    assert "prune step 2, epoch 3" in b["check"]
    cand.write_text(json.dumps({"name": "new.pruned30", "metrics": {"params": 1}}))
    with pytest.raises(rule.RuleInputError, match="no metrics.val_acc"):
        rule.decide(world["new"], robot, cand, world["ref"], [world["gate"]])


def test_the_committed_fast_students_record_reads_as_its_last_recovery() -> None:
    """The prune stage's real record (the fast artifact, 2 steps): BENCHMARKS gives 0.6877 after step 1, 0.6888 after
    step 2 at epoch 4."""
    path = REPO / "models/reference/fer_vgg_w48.fer2013.pruned30.ens3kd.context.pruned25.safetensors.artifact.json"
    val, where = rule._best_val(json.loads(path.read_text()), str(path))
    assert val == pytest.approx(0.6888, abs=1e-4) and where == "prune step 2, epoch 4"


def test_an_unfinished_state_is_not_a_students_record(world) -> None:
    robot = _robot(world["tmp"] / "robot.json", "new.int8", "old.int8", 0.01)
    cand = _record(world["tmp"] / "cand.json", "new", 0.71, unfinished=True)
    with pytest.raises(rule.RuleInputError, match="unfinished"):
        rule.decide(world["new"], robot, cand, world["ref"], [])


def test_main_promotes_only_when_the_rule_holds(world, monkeypatch, capsys) -> None:
    moved = []
    monkeypatch.setattr(rule, "point_current", lambda b: moved.append(Path(b).name))
    cand = _record(world["tmp"] / "cand.json", "new", 0.6950)
    args = ["--bundle", str(world["new"]), "--val-record", str(cand), "--val-against", str(world["ref"]),
            "--gate", world["gate"], "--promote", "--json-out", str(world["tmp"] / "r.json")]
    behind = _robot(world["tmp"] / "behind.json", "new.int8", "old.int8", -0.002)
    assert rule.main(["--robot", str(behind), *args]) == 1 and moved == []
    ahead = _robot(world["tmp"] / "ahead.json", "new.int8", "old.int8", 0.002)
    assert rule.main(["--robot", str(ahead), *args]) == 0 and moved == ["new"]
    assert json.loads((world["tmp"] / "r.json").read_text())["promoted"] is True
    assert rule.main(["--robot", str(world["tmp"] / "missing.json"), *args]) == 2
    assert "no such file" in capsys.readouterr().err
