"""The ablation runner's bookkeeping across sessions: a finished trial is committed as its checkpoint and record,
scored from there and never trained again."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks import bench_ablation as ab


def _finish(root: Path, name: str) -> Path:
    ckpt = ab.checkpoint_of(name, root)
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"weights")
    (ckpt.parent / (ckpt.name + ".artifact.json")).write_text("{}")
    (ckpt.parent / "work").mkdir()
    (ckpt.parent / "work" / "resume.safetensors").write_bytes(b"resume")
    return ckpt


def test_a_finished_trial_is_committed_once_and_not_trained_again(tmp_path, monkeypatch):
    committed, here, clone = tmp_path / "committed", tmp_path / "here", tmp_path / "clone"
    monkeypatch.setattr(ab, "COMMITTED", committed)
    (committed / "base" / "work").mkdir(parents=True)  # the unfinished state an earlier session committed
    (committed / "base" / "work" / "resume.safetensors").write_bytes(b"old")
    ckpt = _finish(here, "base")
    assert ab.finished("base", here) == ckpt
    ab.save_state("base", here)
    kept = sorted(p.relative_to(committed).as_posix() for p in committed.rglob("*") if p.is_file())
    assert kept == [f"base/{ckpt.name}", f"base/{ckpt.name}.artifact.json"]  # the resume state is not needed now
    assert ab.finished("base", clone) == committed / "base" / ckpt.name  # a clean clone scores the committed one

    def no_training(*a, **k):
        raise AssertionError("a finished trial was trained again")

    monkeypatch.setattr(ab.subprocess, "call", no_training)
    assert ab.run_trial("base", clone, []) == 0
    assert ab.finished("crop", clone) is None  # a trial without a checkpoint is not finished
    with pytest.raises(AssertionError, match="trained again"):
        ab.run_trial("crop", clone, [])  # ... and trains


def test_scored_predictions_are_reused_only_for_the_same_checkpoint_and_labels(tmp_path):
    import numpy as np

    y = np.arange(10) % 7
    path = tmp_path / "test_preds.npz"
    assert ab._cached_preds(path, "a" * 64, y) == {}  # nothing scored yet
    np.savez(path, sha256="a" * 64, test_y=y, **{m: (y + i) % 7 for i, m in enumerate(ab.TTAS)})
    got = ab._cached_preds(path, "a" * 64, y)
    assert set(got) == set(ab.TTAS) and np.array_equal(got["flip"], (y + 1) % 7)
    assert ab._cached_preds(path, "b" * 64, y) == {}  # another checkpoint
    assert ab._cached_preds(path, "a" * 64, (y + 1) % 7) == {}  # other test labels


def test_save_state_with_report_only_saves_then_reports(tmp_path, monkeypatch):
    """``--save-state --report-only`` (a session's end) does both; ``--save-state`` alone trains and scores nothing."""
    calls = []
    monkeypatch.setattr(ab, "save_state", lambda name, root: calls.append(("save", name)))
    monkeypatch.setattr(ab, "run_trial", lambda *a: calls.append(("train",)) or 0)
    monkeypatch.setattr(ab, "score", lambda root, names: calls.append(("score", tuple(names))) or {})
    monkeypatch.setattr(ab, "write_report", lambda rows, path, host: path.write_text("report\n"))
    report = tmp_path / "ablation.md"
    assert ab.main(["--trials", "mixup", "cutmix", "--save-state", "--report", str(report)]) == 0
    assert calls == [("save", "mixup"), ("save", "cutmix")] and not report.exists()
    calls.clear()
    assert ab.main(["--trials", "mixup", "cutmix", "--save-state", "--report-only", "--report", str(report)]) == 0
    assert calls == [("save", "mixup"), ("save", "cutmix"), ("score", ("mixup", "cutmix"))] and report.exists()


def test_a_state_that_cannot_be_kept_is_an_error_message_not_a_traceback(tmp_path, monkeypatch, capsys):
    from optimize.state import StateError

    def torn(name, root):
        raise StateError(f"{root / name / 'work'}: the files changed while they were copied (a run writing them?)")

    monkeypatch.setattr(ab, "save_state", torn)
    assert ab.main(["--trials", "mixup", "--save-state", "--report", str(tmp_path / "r.md")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bench_ablation: ") and "changed while they were copied" in err
    assert not (tmp_path / "r.md").exists()  # nothing scored after the error
