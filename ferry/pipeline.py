"""``nox -s distill``: run a recipe end to end through the stages.

teacher (trained when the recipe's teacher checkpoint is missing) → distill → prune → export → quantize.
Every stage writes its file and Artifact record under ``out_dir/<stage>/``; a rerun resumes training where it
stopped and skips stages whose output already exists for the same input.
"""

from __future__ import annotations

import argparse
import json
import logging
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ferry import config as cfgio
from ferry.splits import resolve_source
from models.artifact import Artifact
from optimize.distill import DistillConfig, distill
from optimize.teacher import TeacherConfig, setup_logging, train_teacher

log = logging.getLogger(__name__)

STAGES = ("teacher", "distill", "prune", "export", "quantize")


@dataclass(frozen=True)
class Recipe:
    out_dir: str = "artifacts/run"
    teacher_checkpoint: str = ""  # an existing teacher artifact; "" or missing file = train [teacher]
    stages: tuple[str, ...] = ("distill", "prune", "export", "quantize")
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)
    prune: dict[str, Any] = field(default_factory=dict)  # optimize.prune.PruneConfig fields
    export: dict[str, Any] = field(default_factory=dict)  # export.onnx_export.ExportConfig fields
    quantize: dict[str, Any] = field(default_factory=dict)  # export.quantize.QuantizeConfig fields

    def __post_init__(self) -> None:
        bad = [s for s in self.stages if s not in STAGES[1:]]
        if bad:
            raise ValueError(f"Recipe: unknown stage(s) {bad}; choose from {list(STAGES[1:])}")

    def with_data(self, source: str) -> "Recipe":
        return replace(self, teacher=replace(self.teacher, data=replace(self.teacher.data, source=source)),
                       distill=replace(self.distill, data=replace(self.distill.data, source=source)))


def load_recipe(path: str | Path, overrides: list[str] = ()) -> Recipe:
    path = Path(path)
    d = tomllib.loads(path.read_text())
    return cfgio.from_dict(Recipe, cfgio.apply_overrides(d, list(overrides)), str(path))


def run(recipe: Recipe) -> dict[str, Artifact]:
    out = Path(recipe.out_dir)
    arts: dict[str, Artifact] = {}
    # resolve the data once (loud banner when it is the embedded default) and hand it to every stage
    source, _embedded = resolve_source(recipe.distill.data)
    recipe = recipe.with_data(str(source))
    tck = Path(recipe.teacher_checkpoint) if recipe.teacher_checkpoint else None
    if tck is not None and tck.exists():
        arts["teacher"] = Artifact.load(tck)
        log.info("pipeline: teacher %s (%s)", arts["teacher"].name, tck)
    else:
        if tck is not None:
            log.warning("pipeline: teacher checkpoint %s not found: training [teacher] %s", tck, recipe.teacher.name)
        arts["teacher"] = train_teacher(recipe.teacher, out / "teacher")
    last = arts["teacher"]
    if "distill" in recipe.stages:
        last = arts["distill"] = distill(last, recipe.distill, out / "student")
    defaults = {  # what the later stages inherit from the recipe unless their table says otherwise
        "prune": {"data": {"source": str(source)}, "cache_epochs": recipe.distill.cache_epochs or
                  recipe.distill.loop.epochs},
        "export": {"parity_source": str(source)},
        "quantize": {"calib_source": str(source)},
    }
    for stage in ("prune", "export", "quantize"):
        if stage not in recipe.stages:
            continue
        cfg = _merge(defaults[stage], getattr(recipe, stage))
        last = arts[stage] = _run_optional(stage, last, cfg, out, arts["teacher"])
    summary = {k: {"path": str(a.path), "sha256": a.sha256[:12],
                   "test_accuracy": a.metrics.get("test", {}).get("accuracy")} for k, a in arts.items()}
    log.info("pipeline: done: %s", json.dumps(summary))
    return arts


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _run_optional(stage: str, src: Artifact, cfg_dict: dict[str, Any], out: Path, teacher: Artifact) -> Artifact:
    if stage == "prune":
        from optimize import prune as mod

        cfg = cfgio.from_dict(mod.PruneConfig, cfg_dict, "recipe [prune]")
        return mod.prune(src, cfg, out / "pruned", teacher=teacher)
    if stage == "export":
        from export import onnx_export as mod

        cfg = cfgio.from_dict(mod.ExportConfig, cfg_dict, "recipe [export]")
        return mod.export(src, cfg, out / "onnx")
    from export import quantize as mod

    cfg = cfgio.from_dict(mod.QuantizeConfig, cfg_dict, "recipe [quantize]")
    return mod.quantize(src, cfg, out / "int8")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ferry-distill-recipe", description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", default="recipes/default.toml", help="recipe TOML (see recipes/)")
    ap.add_argument("--data", help="FER2013 folder or CSV for every stage (default: $FER2013_DIR, else the "
                                   "embedded default)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override, e.g. distill.loop.epochs=3")
    args = ap.parse_args(argv)
    setup_logging()
    recipe = load_recipe(args.recipe, args.set)
    if args.data:
        recipe = recipe.with_data(args.data)
    arts = run(recipe)
    print(json.dumps({k: str(a.record_path) for k, a in arts.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
