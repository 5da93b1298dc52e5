"""Every shipped recipe still gives the config of the committed checkpoint it names.

A checkpoint in models/reference records the config it was trained under (``config`` in its ``.artifact.json``). The
recipe that names it (its teacher ``name``, or the ``[distill]`` / ``[prune]`` name of a stage the recipe runs) is
how a user reproduces it; since recipes may extend one another, editing a base silently edits every variant below it.
This holds each recipe to its record, key by key, as the stages' resume fingerprint compares them
(``trainer._semantic``: execution-only and inert settings left out), with the values a run fills in resolved as
the pipeline resolves them:

- ``data.source`` and ``cache_dir`` say where the faces and the cached logits lie, not what they are;
- a key the record lacks was added after the run: the recipe must leave it at its default (what the run had);
- ``[distill] teacher`` is the recipe's ``teacher_checkpoint`` when that is an ensemble card
  (:func:`pipeline.run.with_card_teacher`); a prune-first recipe's ``init_checkpoint`` is its prune stage's output;
  ``[prune]`` inherits through :func:`pipeline.run.stage_configs`;
- a model's ``input_size`` / ``color`` / ``interpolation`` / ``mean`` / ``std`` left empty are the arch's: compared
  as the preprocessing the record holds.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import pytest

from ferry import config as cfgio
from models.artifact import Artifact
from optimize.distill import DistillConfig
from optimize.prune import PruneConfig
from optimize.teacher import ModelConfig, TeacherConfig
from optimize.trainer import _semantic
from pipeline.run import Recipe, load_recipe, stage_configs, with_card_teacher

REPO = Path(__file__).resolve().parents[2]
REFERENCE = REPO / "models" / "reference"
WHERE_ONLY = ("data.source", "cache_dir")  # where the inputs lie, not what they are
PREPROCESS_KEYS = ("input_size", "color", "interpolation", "mean", "std")  # "" / None / 0: the arch's


def _differences(cfg: Any, rec: Artifact, model: ModelConfig | None, model_key: str) -> list[str]:
    got = cfgio.flatten(_semantic(json.loads(json.dumps({"config": asdict(cfg)})))["config"])
    want = cfgio.flatten(_semantic(json.loads(json.dumps({"config": rec.config})))["config"])
    default = cfgio.flatten(json.loads(json.dumps(asdict(type(cfg)()))))
    out = []
    for k in sorted(set(got) | set(want)):
        if k in WHERE_ONLY or (model is not None and k.removeprefix(f"{model_key}.") in PREPROCESS_KEYS):
            continue
        if k not in want:  # the run predates the key: it had the default
            if got[k] != default.get(k):
                out.append(f"{k} = {got[k]!r}, but the run predates the key (default {default.get(k)!r})")
        elif got.get(k) != want[k]:
            out.append(f"{k} = {got.get(k)!r}, the record has {want[k]!r}")
    if model is not None and model.preprocess().to_dict() != rec.preprocessing:
        out.append(f"{model_key} preprocessing {model.preprocess().to_dict()} != the record's {rec.preprocessing}")
    return out


# a one-stage recipe (python -m optimize.teacher|distill|prune --config) by the key only it has: its stage, its
# config class and the field holding its model ("" when none)
ONE_STAGE = {"model": ("teacher", TeacherConfig, "model"), "student": ("distill", DistillConfig, "student"),
             "ratio": ("prune", PruneConfig, "")}


def _stage_runs(path: Path) -> tuple[Recipe | None, list[tuple[str, Any, ModelConfig | None, str]]]:
    """The pipeline recipe (None for a one-stage one) and (stage, config, model, the model's key) for each stage
    of it that writes a checkpoint."""
    d = cfgio.read_toml(path)
    for key, (stage, cls, model_key) in ONE_STAGE.items():
        if key in d:
            cfg = cfgio.load_toml(cls, path)
            return None, [(stage, cfg, getattr(cfg, model_key) if model_key else None, model_key)]
    recipe = load_recipe(path)
    return recipe, _pipeline_checks(recipe)


def _record(name: str) -> Artifact | None:
    path = REFERENCE / f"{name}.safetensors.artifact.json"
    return Artifact.load(path, verify=False) if path.exists() else None


def _pipeline_checks(recipe: Recipe) -> list[tuple[str, Any, ModelConfig | None, str]]:
    """(stage, the config that stage runs under, its model, the model's key) for the recipe's distill and prune."""
    recipe = with_card_teacher(recipe)  # as the pipeline runs it
    prune_cfg, distill_cfg = stage_configs(recipe, "")[0], recipe.distill
    out = []
    for stage in recipe.stages:
        if stage == "distill":
            out.append(("distill", distill_cfg, distill_cfg.student, "student"))
        elif stage == "prune":
            out.append(("prune", prune_cfg, None, ""))
    return out


def test_every_committed_checkpoint_is_reproduced_by_the_recipe_that_names_it() -> None:
    checked, problems = [], []
    for path in sorted((REPO / "recipes").glob("*.toml")):
        rel = path.relative_to(REPO)
        recipe, runs = _stage_runs(path)
        for stage, cfg, model, model_key in runs:
            rec = _record(cfg.name)
            if rec is None:
                continue
            if stage == "distill" and recipe is not None and recipe.prune_first:
                # distil into the pruned net: the start is what this recipe's prune stage wrote
                want = rec.config.get("init_checkpoint", "")
                if not want.endswith(f"/{recipe.prune.name}.safetensors"):
                    problems.append(f"{rel} [distill]: starts from {want!r}, not its prune stage's output")
                cfg = dataclasses.replace(cfg, init_checkpoint=want)
            checked.append(f"{rel}:{stage}")
            problems += [f"{rel} [{stage}] {cfg.name}: {d}" for d in _differences(cfg, rec, model, model_key)]
    assert not problems, "\n".join(problems)
    # the released chain's recipes are among those held (the test would pass vacuously if names drifted)
    for want in ("fer2013_ens_context.toml:distill", "fer2013_ens_context_long.toml:distill",
                 "fer2013_ens_context60_fast90_kd.toml:distill", "teacher_vgg48_long.toml:teacher"):
        assert f"recipes/{want}" in checked, (want, checked)


def test_the_check_fails_on_a_changed_key_and_on_a_key_the_run_predates() -> None:
    """The comparison above can fail: a value the record disagrees with, and a later key moved off its default."""
    recipe = load_recipe(REPO / "recipes" / "fer2013_ens_context.toml")
    rec = _record(recipe.distill.name)
    assert rec is not None
    stage, cfg, model, key = _pipeline_checks(recipe)[0]
    assert _differences(cfg, rec, model, key) == []
    lr = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, lr=cfg.loop.lr * 2))
    assert any(d.startswith("loop.lr = ") for d in _differences(lr, rec, model, key))
    old = dataclasses.replace(rec, config={k: v for k, v in rec.config.items() if k != "merge"})
    assert _differences(cfg, old, model, key) == []  # left at its default: fine
    logit = dataclasses.replace(cfg, merge="logit")
    assert any(d.startswith("merge = 'logit', but the run predates") for d in _differences(logit, old, model, key))
    interp = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, interpolation="nearest"))
    assert any("preprocessing" in d for d in _differences(interp, rec, model=interp.student, model_key="student"))


if __name__ == "__main__":  # pragma: no cover
    pytest.main([__file__])
