"""``nox -s distill``: run a recipe end to end through the stages.

teacher (trained when the recipe's teacher checkpoint is missing) → distill → prune → export → quantize.
Every stage writes its file and Artifact record under ``out_dir/<stage>/``; a rerun resumes training where it
stopped and skips stages whose output already exists for the same input.

The two training stages run in the order ``stages`` lists them, export and quantize after them:
- ``["distill", "prune", …]`` — "prune the KD student": distil, then prune the student with KD recovery.
- ``["prune", "distill", …]`` — "distil into the pruned net": prune ``[distill] init_checkpoint`` (or, when it is
  ``""``, the teacher) with KD recovery from the recipe's teacher, then distil that teacher into the pruned net, whose
  record heads the student's lineage (teacher-or-init → pruned → student → onnx → int8). Issue 19 measured this
  route against the other at an equal graph: 68.77 % against 68.24 % PublicTest at 2.7× less CPU (BENCHMARKS.md,
  "Prune the KD student").
- ``prune_from = "<checkpoint>"`` with ``["prune", …]`` (or ``["prune", "distill", …]``): prune a net that exists
  already, a committed student say, so a chain can continue from it without retraining the stages that made it.
  ``[distill]`` still says what prune inherits (data, aug, seed, the teacher's TTA and cached epochs).

The data is read and split once (``ferry.splits.prepare_source``) and handed to every stage: the teacher (when its
``[data]`` is distill's), distill, prune, and the faces of export's parity check and of quantize's calibration and
agreement sets (drawn from the training slice, unless the recipe names another source for them).

The whole recipe is typed and checked when it loads — every stage table, ``[prune]``, ``[export]`` and
``[quantize]`` included — so a typo or a wrong type is reported before anything trains. An empty data source in
a later stage's table (``[prune.data] source``, ``[export] parity_source``, ``[quantize] calib_source``) and
``[prune] cache_epochs = 0`` mean "the recipe's": the data ``[distill]`` resolved, and the distill cache's epochs.
So that pruning recovery reuses the teacher logits distill cached (same teacher, images, augmentations, seed and
TTA), ``[prune]`` also takes ``[distill]``'s ``teacher_tta`` when its own is ``""``. ``[quantize.calib_data]`` takes
the keys it does not set from ``[distill]``'s data (its source is ``calib_source``), so the int8 record names the
training slice its calibration faces came from.

Inheritance is by key, from what the recipe file says (:func:`recipe_from_dict`), never by comparing a value with
its default: top-level ``[data]``, ``[aug]`` and ``[loop]`` tables are shared by ``[teacher]``, ``[distill]`` and
``[prune]``, each key unless the stage's own table sets it; then ``[prune.data]`` and ``[prune.aug]`` take every key
they do not set from ``[distill]``'s, and ``[prune.loop]`` its ``seed``. So ``seed = 0`` written in ``[prune.loop]``
stays 0.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

from export.onnx_export import ExportConfig, FaceError, ParityError, export
from export.quantize import QuantizationError, QuantizeConfig, quantize
from ferry import config as cfgio, deadline
from ferry.data import DataError, resolve_data_dir
from ferry.io import Busy, folder_lock
from ferry.splits import draw_faces, prepare_source, resized, resolve_source
from models import ensemble as ensemble_card
from models.artifact import Artifact, ArtifactError
from models.checkpoint import CheckpointError
from optimize.distill import DistillConfig, distill
from optimize.kd import CacheMismatch, TeacherError, TeacherSignal
from optimize.prune import PruneConfig, PruneError, prune
from optimize.teacher import TeacherConfig, train_teacher
from optimize import state
from optimize.trainer import ResumeError

log = logging.getLogger(__name__)

STAGES = ("teacher", "distill", "prune", "export", "quantize")
# what a stage raises for input it finds bad while running; anything else is a bug and keeps its traceback
STAGE_ERRORS: tuple[type[BaseException], ...] = (
    Busy, ResumeError, state.StateError, cfgio.ConfigError, DataError, ArtifactError, ensemble_card.CardError,
    TeacherError, CacheMismatch, PruneError, CheckpointError, ParityError, FaceError, QuantizationError,
    FloatingPointError)


@dataclass(frozen=True)
class Recipe:
    out_dir: str = "artifacts/run"
    teacher_checkpoint: str = ""  # an existing teacher artifact or ensemble card; "" = train [teacher]
    train_teacher_if_missing: bool = False  # a teacher_checkpoint that does not exist: train [teacher] (else error)
    stages: tuple[str, ...] = ("distill", "prune", "export", "quantize")
    # the net the prune stage starts from: a checkpoint with its record (a committed student, say); "" = the stage
    # before it (distill's student), or [distill] init_checkpoint when prune runs first, else the teacher
    prune_from: str = ""
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)
    prune: PruneConfig = field(default_factory=PruneConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    quantize: QuantizeConfig = field(default_factory=QuantizeConfig)

    def __post_init__(self) -> None:
        bad = [s for s in self.stages if s not in STAGES[1:]]
        if bad:
            raise ValueError(f"Recipe: unknown stage(s) {bad}; choose from {list(STAGES[1:])}")
        twice = sorted({s for s in self.stages if self.stages.count(s) > 1})
        if twice:
            raise ValueError(f"Recipe: stage(s) {twice} listed twice in stages {list(self.stages)}; list each once")
        rank = {"distill": 0, "prune": 0, "export": 1, "quantize": 2}  # distill and prune: either order
        order = [rank[s] for s in self.stages]
        if order != sorted(order):
            raise ValueError(f"Recipe: stages {list(self.stages)} are out of order: the training stages (distill, "
                             "prune, in either order) come first, then export, then quantize")
        if self.prune_from:
            if "prune" not in self.stages:
                raise ValueError(f"Recipe: prune_from = {self.prune_from!r} names the net to prune, but stages "
                                 f"{list(self.stages)} has no prune; add it, or drop prune_from")
            if "distill" in self.stages and not self.prune_first:
                raise ValueError(f"Recipe: prune_from = {self.prune_from!r} and the distill stage before prune both "
                                 "name the net to prune (distill's student); drop prune_from, or distill")
            if self.prune_first and self.distill.init_checkpoint:
                raise ValueError(f"Recipe: prune_from = {self.prune_from!r} and [distill] init_checkpoint = "
                                 f"{self.distill.init_checkpoint!r} both name the net to prune first; keep one")

    @property
    def prune_first(self) -> bool:
        """``stages`` lists prune before distill: "distil into the pruned net" (see the module's doc)."""
        return ("prune" in self.stages and "distill" in self.stages
                and self.stages.index("prune") < self.stages.index("distill"))

    @property
    def prune_source(self) -> str:
        """The checkpoint the prune stage starts from when it is not the stage before it: ``prune_from``, else
        ``[distill] init_checkpoint`` in a prune-first recipe (the net distill would have started from); ""."""
        return self.prune_from or (self.distill.init_checkpoint if self.prune_first else "")

    def with_data(self, source: str) -> "Recipe":
        return replace(self, teacher=replace(self.teacher, data=replace(self.teacher.data, source=source)),
                       distill=replace(self.distill, data=replace(self.distill.data, source=source)))


SHARED_TABLES = ("data", "aug", "loop")  # top-level tables the training stages inherit key by key
TRAINING_STAGES = ("teacher", "distill", "prune")


def _table(d: dict, key: str, where: str) -> dict:
    v = d.get(key, {})
    if not isinstance(v, dict):
        raise cfgio.ConfigError(f"{where}: [{key}] must be a table, got {type(v).__name__}")
    return v


def recipe_from_dict(d: dict, where: str = "recipe") -> Recipe:
    """The typed recipe from a recipe's dict, with the inheritance of the module's doc applied to the keys the
    dict holds (so an explicit value always wins, even when it equals the default)."""
    d = dict(d)
    shared = {k: _table(d, k, where) for k in SHARED_TABLES if k in d}
    for k in shared:
        d.pop(k)
    stages = {s: dict(_table(d, s, where)) for s in TRAINING_STAGES}
    for s, table in stages.items():
        for k, v in shared.items():
            table[k] = {**v, **_table(table, k, f"{where} [{s}]")}
    distill, prune = stages["distill"], stages["prune"]
    for k in ("data", "aug"):
        prune[k] = {**_table(distill, k, f"{where} [distill]"), **_table(prune, k, f"{where} [prune]")}
    quantize = dict(_table(d, "quantize", where))  # calibration faces from distill's training slice, key by key
    quantize["calib_data"] = {**{k: v for k, v in _table(distill, "data", f"{where} [distill]").items()
                                 if k != "source"}, **_table(quantize, "calib_data", f"{where} [quantize]")}
    d["quantize"] = quantize
    seed = _table(distill, "loop", f"{where} [distill]").get("seed")
    if seed is not None and "seed" not in _table(prune, "loop", f"{where} [prune]"):
        prune["loop"] = {**prune.get("loop", {}), "seed": seed}
    d.update({s: table for s, table in stages.items() if table})
    return cfgio.from_dict(Recipe, d, where)


def load_recipe(path: str | Path, overrides: list[str] = ()) -> Recipe:
    """The typed recipe; a missing or invalid file, an unknown key or a bad value anywhere is a ConfigError."""
    return recipe_from_dict(cfgio.apply_overrides(cfgio.read_toml(path), list(overrides)), str(path))


def stage_configs(recipe: Recipe, source: str) -> tuple[PruneConfig, ExportConfig, QuantizeConfig]:
    """The later stages' configs with what they inherit from the recipe filled in (see the module's doc)."""
    p, e, q, d = recipe.prune, recipe.export, recipe.quantize, recipe.distill
    p = replace(p, data=replace(p.data, source=p.data.source or source),
                teacher_tta=p.teacher_tta or d.teacher_tta,
                cache_epochs=p.cache_epochs or d.cache_epochs or d.loop.epochs)
    return p, replace(e, parity_source=e.parity_source or source), replace(q, calib_source=q.calib_source or source)


def with_card_teacher(recipe: Recipe) -> Recipe:
    """The recipe whose ``teacher_checkpoint`` is an ensemble card, with that card as ``[distill] teacher`` (how
    distill and a later prune stage name it); any other recipe as it is."""
    tck = recipe.teacher_checkpoint
    if tck and ensemble_card.is_card(Path(tck)):
        return replace(recipe, distill=replace(recipe.distill, teacher=str(Path(tck))))
    return recipe


def run(recipe: Recipe, resume_from: str | Path | None = None) -> dict[str, Artifact]:
    """Run the recipe's stages into ``out_dir``, holding its lock (a second run into the same folder is refused;
    under torchrun, rank 0 holds it for every rank). ``resume_from``: a state kept by ``optimize.state keep`` (a
    committed one, from an earlier session), copied into ``out_dir``'s work folders that have none first."""
    if int(os.environ.get("RANK", "0")) != 0:
        return _run(recipe)
    with folder_lock(recipe.out_dir, "pipeline run"):
        out = Path(recipe.out_dir)
        if resume_from is not None:
            state.restore(Path(resume_from), out)
        elif (state.STATE_ROOT / out.name).is_dir() and not (out.is_dir() and state.work_folders(out)):
            log.warning("pipeline: %s has no training state, but %s holds a kept one for a run of this name; to "
                        "continue it, add --resume-from %s (starting afresh now)", out, state.STATE_ROOT / out.name,
                        state.STATE_ROOT / out.name)
        return _run(recipe)


def _portable(path: Path) -> str:
    """``path`` relative to the working directory when it lies under it: a path a stage's resume fingerprint holds
    must not change when the run continues from another clone or worktree (a later session's)."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def _run(recipe: Recipe) -> dict[str, Artifact]:
    out = Path(recipe.out_dir)
    arts: dict[str, Artifact] = {}
    # resolve the data once (loud banner when it is the embedded default) and hand it to every stage
    source, _embedded = resolve_source(recipe.distill.data)
    recipe = recipe.with_data(str(source))
    held: list = []

    def prepared():  # the splits, read and prepared once, at the source's size, for every stage that needs faces
        if not held:
            held.append(prepare_source(recipe.distill.data))
        return held[0]

    tck = Path(recipe.teacher_checkpoint) if recipe.teacher_checkpoint else None
    teacher: Artifact | TeacherSignal | None = None  # what pruning recovery learns from
    teacher_ref = recipe.teacher_checkpoint  # how a later stage names the teacher (distil into the pruned net)
    if tck is not None and ensemble_card.is_card(tck):  # an ensemble card teaches; its member 0 heads the lineage
        recipe = with_card_teacher(recipe)
        teacher = TeacherSignal.from_card(tck, recipe.distill.teacher_tta, recipe.distill.merge)
        arts["teacher"] = teacher.members[0]
        log.info("pipeline: teacher = ensemble card %s (%d members, weights %s, member TTA %s, merge %s)", tck,
                 len(teacher.members), list(teacher.weights), list(teacher.tta), teacher.merge)
    elif tck is not None and tck.exists():
        arts["teacher"] = Artifact.load(tck)
        log.info("pipeline: teacher %s (%s)", arts["teacher"].name, tck)
    else:
        if tck is not None and not recipe.train_teacher_if_missing:
            raise TeacherError(f"teacher_checkpoint {tck} does not exist; fix the path, or set "
                               "train_teacher_if_missing = true in the recipe to train [teacher] into it")
        if tck is not None:
            log.warning("pipeline: teacher checkpoint %s not found: training [teacher] %s", tck, recipe.teacher.name)
        same = recipe.teacher.data == recipe.distill.data
        arts["teacher"] = train_teacher(recipe.teacher, out / "teacher", prepared=resized(
            prepared(), recipe.teacher.model.preprocess()) if same else None)
        teacher_ref = _portable(arts["teacher"].path)
    last = arts["teacher"]
    prune_cfg, export_cfg, quantize_cfg = stage_configs(recipe, str(source))
    if isinstance(teacher, TeacherSignal) and "prune" in recipe.stages:
        teacher = replace(teacher, tta=(prune_cfg.teacher_tta,) * len(teacher.members)
                          if prune_cfg.teacher_tta else teacher.tta)
    for stage in [s for s in recipe.stages if s in ("distill", "prune")]:
        if stage == "distill" and "prune" in arts:  # distil into the pruned net: the teacher stays the recipe's
            cfg = replace(recipe.distill, init_checkpoint=_portable(arts["prune"].path),
                          teacher=recipe.distill.teacher or teacher_ref)
            last = arts["distill"] = distill(arts["prune"], cfg, out / "student", prepared=prepared())
        elif stage == "distill":
            last = arts["distill"] = distill(last, recipe.distill, out / "student", prepared=prepared())
        else:
            src = last
            if recipe.prune_source:  # a net that exists: no stage before prune has to run (or be retrained)
                src = Artifact.load(recipe.prune_source)
                log.info("pipeline: pruning %s (%s)%s", src.name, recipe.prune_source,
                         ", then distilling into it" if recipe.prune_first else "")
            same = prune_cfg.data == recipe.distill.data
            last = arts["prune"] = prune(src, prune_cfg, out / "pruned", teacher=teacher or arts["teacher"],
                                         prepared=prepared() if same else None)
    # export's parity faces and quantize's calibration / agreement faces: the training slice of the same split
    # (unless the recipe names another source for them)
    if "export" in recipe.stages:
        ours = export_cfg.parity_source == str(source) and export_cfg.parity_split == "Training"
        faces = draw_faces(prepared().train_x, export_cfg.parity_n) if ours else None
        last = arts["export"] = export(last, export_cfg, out / "onnx", faces=faces)
    if "quantize" in recipe.stages:
        q = quantize_cfg  # the prepared training slice is the pool when it is the one the config names
        ours = q.calib_split == "train" and q.calib_source == str(source) and \
            q.calib_data == replace(recipe.distill.data, source="")
        pool = prepared().train_x if ours else None
        last = arts["quantize"] = quantize(last, quantize_cfg, out / "int8", pool=pool)
    summary = {k: {"path": str(a.path), "sha256": a.sha256[:12],
                   "test_accuracy": a.metrics.get("test", {}).get("accuracy")} for k, a in arts.items()}
    log.info("pipeline: done: %s", json.dumps(summary))
    return arts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ferry-distill-recipe", description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", default="recipes/default.toml", help="recipe TOML (see recipes/)")
    ap.add_argument("--data", help="FER2013 folder or CSV for every stage (default: $FER2013_DIR, else the "
                                   "embedded default)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override, e.g. distill.loop.epochs=3")
    ap.add_argument("--resume-from", metavar="DIR",
                    help="continue from a state kept by `python -m optimize.state keep` (e.g. the committed "
                         f"{state.STATE_ROOT}/<out_dir's name>): copied into out_dir's work folders that have none")
    ap.add_argument("--stop-by", metavar="WHEN", help="stop the training stages at an epoch boundary so they end by "
                    f"WHEN ({deadline.FORMS}); exit {deadline.EXIT_UNFINISHED}, and the same command continues")
    args = ap.parse_args(argv)
    cfgio.setup_logging()
    try:
        try:
            deadline.set_env(args.stop_by)
        except ValueError as e:
            raise cfgio.ConfigError(str(e)) from e
        recipe = load_recipe(args.recipe, args.set)
        if args.data:
            recipe = recipe.with_data(args.data)
        resolve_data_dir(recipe.distill.data.source or None)  # a mistyped --data: said now, not after the teacher
        tck = Path(recipe.teacher_checkpoint) if recipe.teacher_checkpoint else None
        if tck is not None and ensemble_card.is_card(tck):
            ensemble_card.read(tck)  # a bad card (missing or changed member, bad weights) is bad input
        elif tck is not None and tck.exists():
            Artifact.load(tck)  # a broken teacher record is bad input too: say so before anything runs
        elif tck is not None and not recipe.train_teacher_if_missing:
            raise TeacherError(f"teacher_checkpoint {tck} does not exist; fix the path, or set "
                               "train_teacher_if_missing = true in the recipe to train [teacher] into it")
        if recipe.prune_source:
            Artifact.load(recipe.prune_source)  # the net to prune: a missing file or bad record is said now
        if args.resume_from and not Path(args.resume_from).is_dir():
            raise cfgio.ConfigError(f"--resume-from {args.resume_from}: no such folder; give the folder "
                                    f"`python -m optimize.state keep` wrote (e.g. {state.STATE_ROOT}/<run>)")
        out = Path(recipe.out_dir)
        if out.exists() and not out.is_dir():
            raise cfgio.ConfigError(f"out_dir {out} is a file; choose a folder (or a path that does not exist)")
    except (cfgio.ConfigError, DataError, ArtifactError, ensemble_card.CardError, TeacherError) as e:
        log.error("pipeline: %s", e)
        return 2
    try:
        arts = run(recipe, args.resume_from)
    except STAGE_ERRORS as e:  # found while running (a resume state, a busy folder, a failed check): one line
        log.error("pipeline: %s", e)
        return 1
    except deadline.StopBy as e:  # --stop-by: the stage in flight stopped at an epoch boundary; rerun to continue
        log.warning("pipeline: %s", e)
        return deadline.EXIT_UNFINISHED
    print(json.dumps({k: str(a.record_path) for k, a in arts.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
