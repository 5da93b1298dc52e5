"""An unfinished training between sessions: a run's work folders kept in a committed folder, and restored from it.

A session ends (or its machine is lost) and kills what runs, and a run's ``work/`` folders (resume state, best
checkpoint so far, a prune stage's finished steps) live under ``artifacts/``, which git ignores. ``keep`` copies
every work folder of a run into a folder that is committed — by convention ``models/reference/resume/<run>/``, the
same layout below it — each file with an Artifact record naming it unfinished (``trainer.record_state``); the copy
is taken while the run trains, so it is checked to be one epoch's state (the files' hashes agree before and after
the copy, and the best checkpoint is not newer than the resume state). ``restore`` copies a kept state into a run's
folder that has none of its own, so a clean clone continues where the last session stopped:

    python -m optimize.state keep artifacts/fer2013_ens_context_long --recipe recipes/fer2013_ens_context_long.toml
    git add models/reference/resume/fer2013_ens_context_long && git commit ...
    nox -s distill -- --recipe recipes/fer2013_ens_context_long.toml \\
        --resume-from models/reference/resume/fer2013_ens_context_long      # next session, a clean clone

``weights`` writes the model of a state's last epoch as a checkpoint of its own (the run's best checkpoint's card
with that epoch and its validation accuracy), e.g. to branch a new schedule off an unfinished run through a recipe's
``model.pretrained`` (a learning-rate decay from the middle of a long one):

    python -m optimize.state weights models/reference/resume/vgg48_crop300 models/reference/fer_vgg_w48.crop300.e137.fer2013.safetensors

A restored state is trusted no more than any resume state: the trainer checks its files, epoch and fingerprint
(config, data, teachers) before it continues, and a state of another config is one line naming it and the fix.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from ferry.io import atomic_path, sha256_file as _sha
from optimize.trainer import ResumeError, read_resume_meta, read_resume_tensors, record_state

log = logging.getLogger(__name__)

STATE_ROOT = Path("models/reference/resume")  # where a run's state is committed: STATE_ROOT / <run folder's name>
MAX_FILE_BYTES = 25_000_000  # every committed file stays under this (the project's limit)
RESUME, BEST = "resume.safetensors", "best.safetensors"
RECORD = ".artifact.json"


class StateError(ValueError):
    """A state that cannot be kept or restored: too large to commit, changing under the copy, or damaged."""


def _finished_steps(work: Path) -> set[int]:
    return {int(p.stem[4:]) for p in work.glob("step*.safetensors") if p.stem[4:].isdigit()}


def work_folders(run: Path) -> list[Path]:
    """Every folder under ``run`` that holds a training's state: a resume state (``resume.safetensors``) or a prune
    stage's finished steps (``step<k>.safetensors``). A prune step's recovery folder (``recover<k>``) is left out
    once its step is finished: the step checkpoint replaces it."""
    run = Path(run)
    found = {p.parent for p in run.rglob(RESUME)} | {p.parent for p in run.rglob("step*.safetensors")}
    out = []
    for w in sorted(found):
        if any(part.endswith((".keeping", ".old")) for part in w.relative_to(run).parts):
            continue  # what an interrupted keep left behind
        if w.name.startswith("recover") and w.name[7:].isdigit() and int(w.name[7:]) in _finished_steps(w.parent):
            continue
        out.append(w)
    return out


def state_files(work: Path) -> list[Path]:
    """The files of one work folder's state: the resume state and the parts it names, the best checkpoint so far,
    a prune stage's finished steps."""
    files = []
    if (work / RESUME).is_file():
        meta = read_resume_meta(work / RESUME)  # a damaged state is said now, not after it is committed
        files += [work / RESUME] + [work / n for n in meta["parts"]]
        missing = [f.name for f in files if not f.is_file()]
        if missing:
            raise StateError(f"{work / RESUME}: its parts {missing} are missing; the state is incomplete")
    files += [work / BEST] if (work / BEST).is_file() else []
    return files + sorted(work.glob("step*.safetensors"), key=lambda p: (len(p.name), p.name))


def _consistent(work: Path) -> bool:
    """The best checkpoint is not newer than the resume state (the trainer writes best, then resume)."""
    if not (work / RESUME).is_file() or not (work / BEST).is_file():
        return True
    from models import checkpoint

    epoch = checkpoint.read_card(work / BEST).get("epoch")
    state = read_resume_meta(work / RESUME)["state"]
    return not isinstance(epoch, int) or epoch <= state["epoch"]


def _snapshot(work: Path, dst: Path, tries: int, wait_s: float) -> list[Path]:
    """Copy ``work``'s state files into ``dst`` (a fresh folder) so that they are one moment's files."""
    for attempt in range(tries):
        files = state_files(work)
        before = {f.name: _sha(f) for f in files}
        if dst.exists():
            shutil.rmtree(dst)
        dst.mkdir(parents=True)
        for f in files:
            size = f.stat().st_size
            if size >= MAX_FILE_BYTES:
                raise StateError(f"{f}: {size} bytes, over what may be committed ({MAX_FILE_BYTES}); lower "
                                 "trainer.RESUME_PART_BYTES so the state is split into smaller parts")
            shutil.copy2(f, dst / f.name)
        after = {f.name: _sha(f) for f in state_files(work)}
        copied = {n: _sha(dst / n) for n in before}
        if before == after == copied and _consistent(dst):
            return [dst / n for n in before]
        log.info("state: %s changed during the copy (an epoch was being written); trying again", work)
        time.sleep(wait_s)
    shutil.rmtree(dst, ignore_errors=True)
    raise StateError(f"{work}: its state changed during each of {tries} copies (or its best checkpoint is newer "
                     "than its resume state); keep it between two epochs, or stop the run first")


def _stage_of(folder: str, meta: dict[str, Any] | None, *, prune_steps: bool = False) -> str:
    """The stage a training state trains: what its resume state says (``trainer.fit``'s ``stage``); for a state
    from before it said so, the stage ``folder`` is named for (a pipeline run's ``student/``, ``pruned/``), else
    pruned when it holds finished prune steps (``prune_steps``) or its fingerprint is a prune step's (``step``,
    ``src``), else a teacher when its fingerprint's config is a teacher recipe's (a ``model`` table and no
    ``teacher``: a teacher run keeps its ``work/`` at the run's top, as a distillation does), else a student."""
    from models.artifact import STAGES

    extra = (meta or {}).get("extra")
    extra = extra if isinstance(extra, dict) else {}
    if extra.get("stage") in STAGES:
        return str(extra["stage"])
    if folder in STAGES:
        return folder
    fp = extra.get("fingerprint")
    if prune_steps or (isinstance(fp, dict) and "step" in fp and "src" in fp):
        return "pruned"
    cfg = fp.get("config") if isinstance(fp, dict) else None
    if isinstance(cfg, dict) and isinstance(cfg.get("model"), dict) and "teacher" not in cfg:
        return "teacher"
    return "student"


def keep(run: Path, dest: Path | None = None, *, stage: str | None = None, name: str | None = None,
         tries: int = 5, wait_s: float = 5.0, **about: Any) -> list[Path]:
    """Copy every work folder of ``run`` into ``dest`` (default ``STATE_ROOT / run.name``), the same layout below
    it, each file with an Artifact record (``stage``: default the folder's stage, ``name``: default the run's config
    name; ``about`` goes into the records, e.g. ``recipe=``). A folder already kept is replaced whole, only after
    its new copy is complete. Returns the files written."""
    run = Path(run)
    dest = Path(dest) if dest is not None else STATE_ROOT / run.name
    folders = work_folders(run)
    if not folders:
        raise StateError(f"{run}: no training state under it (no {RESUME} or step<k>.safetensors); is it the "
                         "run's out folder?")
    written: list[Path] = []
    for work in folders:
        rel = work.relative_to(run)
        target = dest / rel
        tmp = target.with_name(target.name + ".keeping")
        try:
            files = _snapshot(work, tmp, tries, wait_s)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        meta = read_resume_meta(tmp / RESUME) if (tmp / RESUME).is_file() else None
        st = stage or _stage_of(rel.parts[0] if rel.parts else "", meta, prune_steps=bool(_finished_steps(tmp)))
        if meta is not None:
            cfg = meta["extra"].get("fingerprint", {}).get("config", {})
            nm = name or (cfg.get("name") if isinstance(cfg, dict) else None) or f"{run.name}.{st}"
            records = record_state(tmp, nm, st, **about)
        else:
            records = []
        records += _step_records(tmp, name, f"{run.name}.{st}", st, about)
        old = target.with_name(target.name + ".old")
        shutil.rmtree(old, ignore_errors=True)
        if target.exists():
            target.rename(old)
        tmp.rename(target)
        shutil.rmtree(old, ignore_errors=True)
        epoch = read_resume_meta(target / RESUME)["state"]["epoch"] if (target / RESUME).is_file() else None
        log.info("state: kept %s -> %s (%s%d files)", work, target,
                 f"epoch {epoch}, " if epoch is not None else "", len(files))
        written += [target / f.name for f in files + records]
    return written


def _step_records(work: Path, name: str | None, fallback: str, stage: str, about: dict[str, Any]) -> list[Path]:
    """A record beside each finished prune step checkpoint: unfinished run, its step, its card's preprocessing."""
    from models import checkpoint
    from models.artifact import Artifact

    out = []
    for f in sorted(work.glob("step*.safetensors")):
        card = checkpoint.read_card(f)
        steps, cfg = card.get("steps", []), card.get("run", {}).get("config", {})
        out.append(Artifact.create(
            name=name or cfg.get("name") or fallback, stage=stage, path=f, config=cfg,
            preprocessing=card.get("preprocessing", {}),
            metrics={"unfinished": True, **about, "role": f"finished prune step {f.stem[4:]} (the run resumes "
                     "after it)", "steps": steps}).save())
    return out


def restore(src: Path, run: Path) -> list[Path]:
    """Copy the state kept in ``src`` into ``run``'s work folders that have none of their own (a folder with its own
    state keeps it, and says which is newer). Every file is checked against its record's sha256 first. Returns the
    files copied."""
    from models.artifact import Artifact, ArtifactError

    src, run = Path(src), Path(run)
    if not src.is_dir():
        raise StateError(f"{src}: no kept state there (a folder written by `python -m optimize.state keep`)")
    folders = work_folders(src)
    if not folders:
        raise StateError(f"{src}: no training state under it (no {RESUME} or step<k>.safetensors)")
    copied: list[Path] = []
    for kept in folders:
        rel = kept.relative_to(src)
        target = run / rel
        files = state_files(kept)
        for f in files:
            if (f.parent / (f.name + RECORD)).is_file():
                try:
                    Artifact.load(f)  # verifies the file against its record
                except ArtifactError as e:
                    raise StateError(f"{f}: does not match its record ({e}); the kept state is damaged: restore "
                                     "it from git (git checkout -- <path>)") from None
        own = [f for f in files if (target / f.name).exists()]
        if own:
            log.warning("state: %s has its own state (%s); the kept one in %s is not copied: %s", target,
                        ", ".join(f.name for f in own), kept, _which_newer(target, kept))
            continue
        target.mkdir(parents=True, exist_ok=True)
        for f in files:
            with atomic_path(target / f.name) as tmp:
                shutil.copy2(f, tmp)
            copied.append(target / f.name)
        epoch = read_resume_meta(kept / RESUME)["state"]["epoch"] if (kept / RESUME).is_file() else None
        log.info("state: restored %s -> %s (%s%d files)", kept, target,
                 f"epoch {epoch}, " if epoch is not None else "", len(files))
    return copied


def weights(state: Path, out: Path) -> Path:
    """Write the model of the last epoch of the training state in ``state`` (a work folder, or a run or kept folder
    with one work folder holding a resume state) to ``out``: a ferry checkpoint with the card of the folder's best
    checkpoint, its ``epoch`` and ``val_acc`` those of the last epoch, and ``weights_of`` naming the resume state;
    plus an Artifact record beside it (role: the last epoch's weights; unfinished unless that epoch is the last of
    the run's ``loop.epochs``). Returns ``out``."""
    from models import checkpoint
    from models.artifact import Artifact

    state, out = Path(state), Path(out)
    works = [state] if (state / RESUME).is_file() else [w for w in work_folders(state) if (w / RESUME).is_file()]
    if len(works) != 1:
        raise StateError(f"{state}: {'no' if not works else len(works)} training states with a {RESUME} under it; "
                         f"name the one work folder whose last epoch to write"
                         + (f" ({', '.join(str(w) for w in works)})" if works else ""))
    work = works[0]
    best = work / BEST
    if not best.is_file():
        raise StateError(f"{work}: no {BEST} beside its {RESUME}, so no card says what model it holds (a prune "
                         "step's recovery keeps its best in memory; use the step's checkpoint instead)")
    if out.suffix != ".safetensors":
        raise StateError(f"{out}: the checkpoint to write must be a .safetensors file")
    meta = read_resume_meta(work / RESUME)
    tensors = {k[6:]: v for k, v in read_resume_tensors(work / RESUME, meta).items() if k.startswith("model.")}
    model, card = checkpoint.load_model(best)
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as e:
        raise StateError(f"{work / RESUME}: its model does not fit the card of {best} "
                         f"({str(e).splitlines()[0][:160]})") from None
    st = meta["state"]
    last = st["history"][-1] if st["history"] else {}
    card = {**card, "epoch": st["epoch"], "val_acc": last.get("val_acc"),
            "weights_of": {"resume_state": str(work / RESUME), "sha256": _sha(work / RESUME), "epoch": st["epoch"],
                           "best_epoch": st["best_epoch"], "best_val_acc": st["best_acc"]}}
    out.parent.mkdir(parents=True, exist_ok=True)
    checkpoint.save_model(out, model, card)
    fp = meta["extra"].get("fingerprint", {})
    cfg = fp.get("config", {}) if isinstance(fp.get("config"), dict) else {}
    total = cfg["loop"].get("epochs") if isinstance(cfg.get("loop"), dict) else None
    finished = isinstance(total, int) and st["epoch"] >= total  # the state of a run's last epoch: a result
    Artifact.create(name=f"{cfg.get('name') or work.parent.name}.e{st['epoch']:04d}",
                    stage=_stage_of(work.parent.name, meta), path=out, config=cfg,
                    preprocessing=card["preprocessing"], labels=card.get("labels"),
                    metrics={"unfinished": not finished, "role": f"the weights of epoch {st['epoch']} (the last of "
                             + (f"the run's {total} epochs" if finished else "the state") + "), not its best by "
                             "validation", "epoch": st["epoch"], "val_acc": last.get("val_acc"),
                             "history": st["history"], "data_hash": fp.get("data"),
                             "weights_of": card["weights_of"]}).save()
    log.info("state: wrote the weights of epoch %d of %s -> %s (val %.4f; best %.4f at %d)", st["epoch"], work, out,
             last.get("val_acc", float("nan")), st["best_acc"], st["best_epoch"])
    return out


def _which_newer(here: Path, kept: Path) -> str:
    try:
        a = read_resume_meta(here / RESUME)["state"]["epoch"]
        b = read_resume_meta(kept / RESUME)["state"]["epoch"]
    except (ResumeError, FileNotFoundError):
        return "delete the folder to use the kept state"
    if a >= b:
        return f"it is at epoch {a}, the kept one at {b}"
    return f"it is at epoch {a}, the kept one at {b}: delete {here} to continue from the kept one"


def main(argv: list[str] | None = None) -> int:
    from ferry import config as cfgio

    ap = argparse.ArgumentParser(prog="python -m optimize.state", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    k = sub.add_parser("keep", help="copy a run's work folders (with records) into a folder to commit")
    k.add_argument("run", type=Path, help="the run's out folder, e.g. artifacts/fer2013_ens_context_long")
    k.add_argument("--to", type=Path, help=f"where to keep it (default {STATE_ROOT}/<run folder's name>)")
    k.add_argument("--recipe", help="the recipe that trains it (written into the records)")
    r = sub.add_parser("restore", help="copy a kept state into a run's out folder that has none")
    r.add_argument("kept", type=Path, help=f"a kept state, e.g. {STATE_ROOT}/fer2013_ens_context_long")
    r.add_argument("run", type=Path, help="the run's out folder")
    w = sub.add_parser("weights", help="write the model of a state's last epoch as a checkpoint (with a record)")
    w.add_argument("state", type=Path, help="a work folder, or a run or kept folder with one training state")
    w.add_argument("out", type=Path, help="the .safetensors checkpoint to write")
    args = ap.parse_args(argv)
    cfgio.setup_logging()
    try:
        if args.cmd == "keep":
            about = {"recipe": args.recipe} if args.recipe else {}
            files = keep(args.run, args.to, **about)
            print(f"kept {len(files)} files in {args.to or STATE_ROOT / args.run.name}; commit them with git add")
        elif args.cmd == "weights":
            print(f"wrote {weights(args.state, args.out)}")
        else:
            files = restore(args.kept, args.run)
            print(f"restored {len(files)} files into {args.run}")
    except (StateError, ResumeError) as e:
        log.error("state: %s", e)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
