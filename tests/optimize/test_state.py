"""A run's state kept in a committed folder and restored into a clean clone continues the run exactly."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from ferry_robot.preprocess import Preprocess
from models import checkpoint, registry
from models.artifact import Artifact
from optimize import augment, state, trainer

CARD = {"arch": "fer_vgg", "model_kwargs": {"widths": [4, 8], "depth": 1}, "num_classes": 7, "in_chans": 1,
        "preprocessing": Preprocess().to_dict()}


def _fit(work: Path, epochs: int, max_run: int | None = None, *, config: dict | None = None,
         stage: str | None = None) -> torch.nn.Module:
    """A tiny distill-like run: best.safetensors (card with its epoch) and the resume state in ``work``
    (``config``: the fingerprint's config; ``stage``: what the trainer is told the run trains)."""
    torch.manual_seed(0)
    model = registry.build("fer_vgg", widths=(4, 8), depth=1)
    rng = np.random.default_rng(0)
    y = rng.integers(0, 7, 96)
    x = rng.integers(0, 256, (96, 48, 48), dtype=np.uint8)
    x[:, :8, :8] = (y * 36)[:, None, None]
    cfg = trainer.LoopConfig(epochs=epochs, batch_size=32, lr=3e-3, threads=1, seed=0, patience=100)
    fp = {"config": config or {"name": "tiny.student", "loop": {"epochs": epochs}}, "data": "abc"}
    trainer.fit(model, x, y, x[:32], y[:32], Preprocess(), cfg, augment.AugConfig(), work, fingerprint=fp,
                max_epochs_this_run=max_run, stage=stage, on_best=lambda m, st: checkpoint.save_model(
                    work / "best.safetensors", m, {**CARD, "epoch": st.epoch}))
    return model


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_a_kept_state_restored_into_a_clean_clone_continues_bit_identically(tmp_path: Path) -> None:
    full = _fit(tmp_path / "full" / "student" / "work", 3)
    run, kept, clone = tmp_path / "run", tmp_path / "kept", tmp_path / "clone"
    _fit(run / "student" / "work", 3, max_run=1)  # the session ends after epoch 1
    written = state.keep(run, kept, recipe="r.toml")
    assert sorted(p.relative_to(kept).as_posix() for p in written) == [
        "student/work/best.safetensors", "student/work/best.safetensors.artifact.json",
        "student/work/resume.safetensors", "student/work/resume.safetensors.artifact.json"]
    for rec in (kept / "student" / "work").glob("*.artifact.json"):
        art = Artifact.load(rec)  # verifies the kept file against its record
        assert art.name == "tiny.student" and art.stage == "student"
        m = art.metrics
        assert m["unfinished"] is True and m["epochs_run"] == 1 and m["recipe"] == "r.toml"

    restored = state.restore(kept, clone)  # the state files; their records stay with the kept copy
    assert sorted(p.name for p in restored) == ["best.safetensors", "resume.safetensors"]
    assert _files(clone / "student" / "work") == {k: v for k, v in _files(kept / "student" / "work").items()
                                                  if not k.endswith(".artifact.json")}
    resumed = _fit(clone / "student" / "work", 3)  # the next session's run, on the clean clone
    for (k, a), (_, b) in zip(full.state_dict().items(), resumed.state_dict().items()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=k)

    before = _files(kept)
    state.keep(clone, kept)  # keeping again replaces the folder whole, with the later epoch
    assert _files(kept) != before
    assert trainer.read_resume_meta(kept / "student" / "work" / "resume.safetensors")["state"]["epoch"] == 3
    assert not list(kept.rglob("*.keeping")) and not list(kept.rglob("*.old"))


def test_restore_keeps_a_folder_that_has_its_own_state_and_says_which_is_newer(tmp_path: Path, caplog) -> None:
    _fit(tmp_path / "a" / "student" / "work", 3, max_run=2)
    state.keep(tmp_path / "a", tmp_path / "kept")
    here = tmp_path / "b" / "student" / "work"
    _fit(here, 3, max_run=1)
    own = _files(here)
    with caplog.at_level(logging.WARNING):
        assert state.restore(tmp_path / "kept", tmp_path / "b") == []
    assert _files(here) == own
    assert "it is at epoch 1, the kept one at 2: delete" in caplog.text


def test_a_damaged_kept_file_is_refused_naming_it(tmp_path: Path) -> None:
    _fit(tmp_path / "run" / "student" / "work", 2, max_run=1)
    state.keep(tmp_path / "run", tmp_path / "kept")
    best = tmp_path / "kept" / "student" / "work" / "best.safetensors"
    raw = bytearray(best.read_bytes())
    raw[-1] ^= 0xFF
    best.write_bytes(bytes(raw))
    with pytest.raises(state.StateError, match="best.safetensors: does not match its record"):
        state.restore(tmp_path / "kept", tmp_path / "clone")
    assert not (tmp_path / "clone" / "student" / "work" / "resume.safetensors").exists()
    with pytest.raises(state.StateError, match="no kept state there"):
        state.restore(tmp_path / "nowhere", tmp_path / "clone")


def test_a_copy_taken_between_the_best_and_the_resume_write_is_not_kept(tmp_path: Path) -> None:
    """The trainer writes best (epoch e), then resume (epoch e): a copy in between would pair epoch e's best with
    epoch e-1's resume state; keep retries and, if the files never settle, refuses."""
    work = tmp_path / "run" / "student" / "work"
    _fit(work, 3, max_run=1)
    model, _ = checkpoint.load_model(work / "best.safetensors")
    checkpoint.save_model(work / "best.safetensors", model, {**CARD, "epoch": 2})  # epoch 2's best, epoch 1's resume
    with pytest.raises(state.StateError, match="changed during each of 2 copies .or its best checkpoint is newer"):
        state.keep(tmp_path / "run", tmp_path / "kept", tries=2, wait_s=0)
    assert not (tmp_path / "kept" / "student" / "work").exists() and not list((tmp_path / "kept").rglob("*.keeping"))


def test_a_file_over_the_commit_limit_is_refused(tmp_path: Path, monkeypatch) -> None:
    _fit(tmp_path / "run" / "student" / "work", 2, max_run=1)
    monkeypatch.setattr(state, "MAX_FILE_BYTES", 1000)
    with pytest.raises(state.StateError, match="over what may be committed"):
        state.keep(tmp_path / "run", tmp_path / "kept")
    with pytest.raises(state.StateError, match="no training state under it"):
        state.keep(tmp_path / "kept", tmp_path / "elsewhere")


def test_a_prune_steps_recovery_folder_is_left_out_once_its_step_is_done(tmp_path: Path) -> None:
    work = tmp_path / "run" / "pruned" / "work"
    for f in ("step1.safetensors", "recover1/resume.safetensors", "recover2/resume.safetensors"):
        (work / f).parent.mkdir(parents=True, exist_ok=True)
        (work / f).write_bytes(b"")
    (tmp_path / "run" / "student" / "work.keeping").mkdir(parents=True)  # an interrupted keep's leftovers
    (tmp_path / "run" / "student" / "work.keeping" / "resume.safetensors").write_bytes(b"")
    assert [p.relative_to(tmp_path / "run").as_posix() for p in state.work_folders(tmp_path / "run")] == [
        "pruned/work", "pruned/work/recover2"]


def test_weights_writes_the_last_epoch_not_the_best_and_a_recipe_can_start_from_it(tmp_path: Path,
                                                                                    monkeypatch) -> None:
    from models import pretrained

    monkeypatch.setattr(trainer, "RESUME_PART_BYTES", 2_000)  # model tensors spill into part files too
    work = tmp_path / "run" / "teacher" / "work"
    last = _fit(work, 3)
    meta = trainer.read_resume_meta(work / "resume.safetensors")
    assert meta["parts"], "the test needs a state in parts"
    out = state.weights(tmp_path / "run", tmp_path / "e3.safetensors")  # the run folder names its one state
    model, card = checkpoint.load_model(out)
    for k, v in last.state_dict().items():
        torch.testing.assert_close(model.state_dict()[k], v, rtol=0, atol=0, msg=k)
    hist = meta["state"]["history"]
    assert card["epoch"] == 3 and card["val_acc"] == hist[-1]["val_acc"]
    assert card["weights_of"]["best_epoch"] == meta["state"]["best_epoch"]
    art = Artifact.load(out)  # the record verifies the file
    assert art.metrics["epoch"] == 3 and art.name == "tiny.student.e0003"
    assert art.metrics["unfinished"] is False and "the run's 3 epochs" in art.metrics["role"]  # epoch 3 of 3
    _fit(tmp_path / "half" / "teacher" / "work", 3, max_run=2)
    half = Artifact.load(state.weights(tmp_path / "half", tmp_path / "e2.safetensors"))
    assert half.metrics["unfinished"] is True and half.metrics["epoch"] == 2 and "the state" in half.metrics["role"]

    fresh = registry.build("fer_vgg", widths=(4, 8), depth=1)
    rec = pretrained.load_pretrained(fresh, str(out), "fer_vgg")  # a recipe's model.pretrained = that file
    assert rec["n_loaded"] == rec["n_source"] == len(last.state_dict()) and not rec["reinitialised"]
    for k, v in last.state_dict().items():
        torch.testing.assert_close(fresh.state_dict()[k], v, rtol=0, atol=0, msg=k)


def test_weights_refuses_a_folder_without_one_state_a_card_or_a_safetensors_name(tmp_path: Path) -> None:
    with pytest.raises(state.StateError, match="no training states"):
        state.weights(tmp_path, tmp_path / "w.safetensors")
    work = tmp_path / "run" / "work"
    _fit(work, 1)
    with pytest.raises(state.StateError, match="must be a .safetensors"):
        state.weights(work, tmp_path / "w.pth")
    (work / "best.safetensors").unlink()
    with pytest.raises(state.StateError, match="no best.safetensors"):
        state.weights(work, tmp_path / "w.safetensors")


def test_kept_states_and_written_weights_name_the_stage_the_run_trains(tmp_path: Path) -> None:
    """A teacher run keeps its work/ at the run's top, as a distillation does: the stage comes from the resume state
    (trainer.fit's ``stage``), else, for a state from before it said so, from its fingerprint's config."""
    teacher_cfg = {"name": "tiny.teacher", "model": {"arch": "fer_vgg"}, "loop": {"epochs": 2}}
    distill_cfg = {"name": "tiny.kd", "student": {"arch": "fer_vgg"}, "teacher": "t.safetensors", "loop": {}}
    runs = {"told": ({"config": teacher_cfg, "stage": "teacher"}, "teacher"),
            "legacy_teacher": ({"config": teacher_cfg}, "teacher"),  # a state written before fit took a stage
            "legacy_distill": ({"config": distill_cfg}, "student"),
            "told_pruned": ({"config": distill_cfg, "stage": "pruned"}, "pruned")}  # what it is told wins
    for run, (kw, want) in runs.items():
        _fit(tmp_path / run / "work", 2, max_run=1, **kw)
        meta = trainer.read_resume_meta(tmp_path / run / "work" / "resume.safetensors")
        assert meta["extra"].get("stage") == kw.get("stage")
        for rec in state.keep(tmp_path / run, tmp_path / "kept" / run):
            if rec.name.endswith(".artifact.json"):
                assert Artifact.load(rec).stage == want, (run, rec.name)
        out = state.weights(tmp_path / run, tmp_path / f"{run}.e1.safetensors")
        assert Artifact.load(out).stage == want, run
    # a pipeline run's folder names the stage; finished prune steps make a prune stage
    assert state._stage_of("pruned", None) == "pruned"
    assert state._stage_of("work", None, prune_steps=True) == "pruned"
    assert state._stage_of("work", {"extra": {"fingerprint": {"config": {}, "step": 1, "src": "ab"}}}) == "pruned"
    assert state._stage_of("work", None) == "student"


def test_every_committed_teacher_state_resumes_under_the_recipe_it_names() -> None:
    """A kept teacher state (models/reference/resume) is continued next session by the recipe its records name;
    the trainer refuses a resume whose fingerprint differs, so that recipe (through its ``extends`` chain, if a
    variant) must still give the state's config, else the committed hours cannot be continued."""
    from dataclasses import asdict

    from ferry import config as cfgio
    from optimize.teacher import TeacherConfig

    repo = Path(__file__).resolve().parents[2]
    records = [Artifact.load(r, verify=False) for r in
               sorted((repo / state.STATE_ROOT).glob("*/work/resume.safetensors.artifact.json"))]
    for rec in records:
        assert rec.metrics.get("recipe"), f"{rec.path}: the kept state names no recipe (keep it with --recipe)"
    # the stage as `keep` reads it (the vgg48 state's records predate `stage` and say student)
    teachers = [rec for rec in records if state._stage_of(
        "work", trainer.read_resume_meta(rec.path.parent / state.RESUME)) == "teacher"]
    if not teachers:
        pytest.skip("no kept teacher state is committed")
    for rec in teachers:
        recipe, rec_path = rec.metrics["recipe"], rec.path
        cfg = cfgio.load_toml(TeacherConfig, repo / recipe)
        semantic = trainer._semantic(json.loads(json.dumps({"config": asdict(cfg)})))  # as fit compares it
        assert semantic["config"] == rec.config, \
            f"{recipe} no longer gives the config of the state kept in {rec_path.parent.parent}"
