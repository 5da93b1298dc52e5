"""benchmarks/plot_curve.py reads a run's validation curve from what ferry keeps (a resume state, a kept state's
folder, a finished checkpoint's record) and refuses anything else with one line naming the input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from benchmarks import plot_curve as pc
from optimize import trainer


def _history(n: int) -> list[dict]:
    """n epochs whose validation rises by 2 pt an epoch, then the last three are .55 .54 and the best, .56."""
    vals = [0.30 + 0.02 * i for i in range(n - 3)] + [0.55, 0.54, 0.56]
    return [{"epoch": i + 1, "train_loss": 1.5 - 0.01 * i, "train_acc": 0.3 + 0.01 * i, "val_acc": v,
             "lr": 1e-3, "epoch_s": 300.0 + i, "img_per_s": 80.0} for i, v in enumerate(vals)]


def _resume_state(work: Path, hist: list[dict]) -> Path:
    work.mkdir(parents=True)
    model = torch.nn.Linear(4, 3)
    opt = torch.optim.AdamW(model.parameters())
    model(torch.zeros(2, 4)).sum().backward()
    opt.step()
    best = max(hist, key=lambda h: h["val_acc"])
    state = trainer.TrainState(epoch=len(hist), step=10 * len(hist), best_acc=best["val_acc"],
                               best_epoch=best["epoch"], history=hist)
    trainer.save_resume(work / "resume.safetensors", model, opt, state, {"fingerprint": {}})
    return work / "resume.safetensors"


def test_a_kept_states_folder_gives_its_curve_plot_and_report(tmp_path: Path, capsys) -> None:
    hist = _history(14)
    _resume_state(tmp_path / "kept" / "work", hist)
    out = tmp_path / "docs" / "curve"
    assert pc.main([str(tmp_path / "kept"), "--epochs", "300", "--window", "5", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (tmp_path / "docs" / "curve.png").stat().st_size > 1000
    md = (tmp_path / "docs" / "curve.md").read_text()
    best = max(hist, key=lambda h: h["val_acc"])
    assert summary["best_epoch"] == best["epoch"] == 14 and summary["epochs_done"] == 14
    assert f"best validation: {best['val_acc']:.4f} at epoch 14" in md and "resume state" in md
    # the last 5 epochs' best (.56) against the best of epochs 1-9 (.30 + .02 * 8 = .46): +10 pt
    assert summary["gain_recent"] == pytest.approx(0.10)
    assert "+10.00 pt" in md
    assert summary["left_s"] == pytest.approx((300 - 14) * (300.0 + 6.5))
    assert md.count("\n| ") == 14 + 1  # a row per epoch, plus the header


def test_against_sets_other_runs_beside_it_at_the_same_epoch_and_at_their_ends(tmp_path: Path, capsys) -> None:
    _resume_state(tmp_path / "long" / "work", _history(14))  # best .56 at 14
    longer, shorter = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    for ckpt, n in ((longer, 20), (shorter, 8)):
        ckpt.write_bytes(b"w")
        (tmp_path / f"{ckpt.name}.artifact.json").write_text(json.dumps({"metrics": {"history": _history(n)}}))
    out = tmp_path / "curve"
    assert pc.main([str(tmp_path / "long"), "--against", f"{longer}=w48, 20 epochs", "--against", str(shorter),
                    "--out", str(out)]) == 0
    md = (tmp_path / "curve.md").read_text()
    # the 20-epoch run at epoch 14: .30 + .02 * 13 = .56, also its best up to then; its best .62 at epoch 17
    rows = [line for line in md.splitlines() if line.startswith("| w48, 20 epochs |")]
    assert rows == ["| w48, 20 epochs | 0.5600 | 0.5600 | 0.6200 (17) | 20 | +0.00 pt |"]
    # the 8-epoch run ended before epoch 14: its best .56 (epoch 8) is also its best up to then
    rows = [line for line in md.splitlines() if line.startswith(f"| {shorter} |")]
    assert rows == [f"| {shorter} | — (shorter) | 0.5600 | 0.5600 (8) | 8 | +0.00 pt |"]
    assert f"--against '{longer}=w48, 20 epochs' --against {shorter}" in md  # the command as run, quoted
    assert pc.main([str(tmp_path / "long"), "--against", str(tmp_path / "none"), "--out", str(out)]) == 2
    assert "none: no such file or folder" in capsys.readouterr().err


def test_with_the_schedules_length_other_runs_are_set_beside_it_at_the_same_point_of_their_schedules(
        tmp_path: Path) -> None:
    # this run: 14 of 40 epochs done (35 %); best .56. The other: 20 epochs by its record's loop.epochs, so the same
    # point is its epoch round(.35 * 20) = 7, where its best was .30 + .02 * 6 = .42 and its lr 7e-4 (rows set below)
    _resume_state(tmp_path / "long" / "work", _history(14))
    ckpt = tmp_path / "short.safetensors"
    ckpt.write_bytes(b"w")
    ref = [dict(h, lr=1e-4 * h["epoch"]) for h in _history(20)]
    (tmp_path / "short.safetensors.artifact.json").write_text(
        json.dumps({"config": {"loop": {"epochs": 20}}, "metrics": {"history": ref}}))
    assert pc.schedule_length(ckpt) == 20 and pc.schedule_length(tmp_path / "long") is None
    assert pc.main([str(tmp_path / "long"), "--epochs", "40", "--against", f"{ckpt}=short", "--out",
                    str(tmp_path / "c")]) == 0
    md = (tmp_path / "c.md").read_text()
    assert "(14 of 40 epochs = 35% done, lr 1.00e-03)" in md
    rows = [r for r in md.splitlines() if r.startswith("| short | 7")]
    # the window means over the last 10 % of each schedule: its epochs 6-7 (val .40 .42, train .35 .36) and this
    # run's epochs 11-14 (val .50 .55 .54 .56, train .40-.43)
    assert rows == ["| short | 7 of 20 | 7.00e-04 | 0.4200 | +14.00 pt | 0.4100 (epochs 6–7) | "
                    "0.5375 (epochs 11–14): +12.75 pt | 0.355 / 0.415 |"]
    assert "its mean val over the last 10% of its schedule before it" in md
    # a record that names no schedule: the epochs it ran are its schedule (20 here, the same point again epoch 7)
    (tmp_path / "short.safetensors.artifact.json").write_text(json.dumps({"metrics": {"history": ref}}))
    assert pc.compare(_history(14), ref, 40)["same_point_epoch"] == 7
    # without --epochs there is no schedule to set it against: no such table
    assert pc.main([str(tmp_path / "long"), "--against", f"{ckpt}=short", "--out", str(tmp_path / "d")]) == 0
    assert "same point of the schedule" not in (tmp_path / "d.md").read_text()


def test_a_finished_checkpoints_record_is_read_when_there_is_no_resume_state(tmp_path: Path) -> None:
    ckpt = tmp_path / "t.safetensors"
    ckpt.write_bytes(b"weights")
    hist = _history(6)
    (tmp_path / "t.safetensors.artifact.json").write_text(json.dumps({"metrics": {"history": hist}}))
    got, source = pc.read_history(ckpt)
    assert got == hist and source.startswith("finished checkpoint's record")
    (tmp_path / "t.safetensors.artifact.json").write_text(json.dumps({"metrics": {"history": hist,
                                                                                   "unfinished": True}}))
    assert pc.read_history(ckpt)[1].startswith("kept unfinished run's record")


def test_the_resume_state_wins_over_its_kept_record(tmp_path: Path) -> None:
    resume = _resume_state(tmp_path / "work", _history(8))
    (tmp_path / "work" / "resume.safetensors.artifact.json").write_text(
        json.dumps({"metrics": {"history": _history(5), "unfinished": True}}))
    hist, source = pc.read_history(resume)
    assert len(hist) == 8 and source.startswith("resume state")


def _junk(d: Path) -> Path:
    (d / "x.safetensors").write_bytes(b"junk")
    return d / "x.safetensors"


def _empty_history(d: Path) -> Path:
    (d / "y.safetensors").write_bytes(b"w")
    (d / "y.safetensors.artifact.json").write_text(json.dumps({"metrics": {"history": []}}))
    return d / "y.safetensors"


@pytest.mark.parametrize("make, fragment", [
    (lambda d: d / "nothing", "no such file or folder"),
    (lambda d: d, "neither a resume state"),
    (_junk, "neither a resume state (" ),
    (_empty_history, "has no epochs"),
], ids=["missing", "empty folder", "not a resume state", "empty history"])
def test_an_input_without_a_history_is_one_line_and_exit_2(tmp_path: Path, capsys, make, fragment) -> None:
    path = make(tmp_path)
    assert pc.main([str(path), "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err and "\n" not in err, err
    assert not (tmp_path / "c.png").exists()


def test_shift_sets_a_branch_beside_the_other_runs_epochs_after_the_branch_point(tmp_path: Path, capsys) -> None:
    _resume_state(tmp_path / "branch" / "work", _history(5))  # best .56 at 5
    ref = tmp_path / "a.safetensors"
    ref.write_bytes(b"w")
    (tmp_path / "a.safetensors.artifact.json").write_text(json.dumps({"metrics": {"history": _history(20)}}))
    out = tmp_path / "curve"
    assert pc.main([str(tmp_path / "branch"), "--against", f"{ref}=w48", "--shift", "10", "--out", str(out)]) == 0
    md = (tmp_path / "curve.md").read_text()
    # the branch's epoch 5 beside the reference's epoch 15: .30 + .02 * 14 = .58, also its best over 11-15;
    # its best after the shift .62 (epoch 17, shown as 7), 10 epochs after the shift; .56 - .58 = -2 pt
    rows = [line for line in md.splitlines() if line.startswith("| w48, from its epoch 11 |")]
    assert rows == ["| w48, from its epoch 11 | 0.5800 | 0.5800 | 0.6200 (7) | 10 | -2.00 pt |"]
    assert pc.main([str(tmp_path / "branch"), "--against", str(ref), "--shift", "20", "--out", str(out)]) == 2
    assert "none after --shift 20" in capsys.readouterr().err
