from __future__ import annotations

from pathlib import Path

import pytest

from ferry import config as cfgio
from ferry.pipeline import Recipe, load_recipe
from optimize.teacher import TeacherConfig


def test_unknown_key_names_key_and_file(tmp_path: Path) -> None:
    f = tmp_path / "r.toml"
    f.write_text("[loop]\nepochz = 3\n")
    with pytest.raises(cfgio.ConfigError, match=r"r.toml.loop: unknown key\(s\) \['epochz'\]"):
        cfgio.load_toml(TeacherConfig, f)


def test_wrong_type_is_an_error(tmp_path: Path) -> None:
    f = tmp_path / "r.toml"
    f.write_text("[loop]\nepochs = 'three'\n")
    with pytest.raises(cfgio.ConfigError, match="loop.epochs: expected an integer"):
        cfgio.load_toml(TeacherConfig, f)


def test_validation_runs(tmp_path: Path) -> None:
    with pytest.raises(cfgio.ConfigError, match="epochs must be >= 1"):
        cfgio.from_dict(TeacherConfig, {"loop": {"epochs": 0}})


def test_overrides_and_shipped_recipes_parse() -> None:
    d = cfgio.apply_overrides({}, ["loop.epochs=5", "name=x", "aug.flip=false"])
    cfg = cfgio.from_dict(TeacherConfig, d)
    assert cfg.loop.epochs == 5 and cfg.name == "x" and cfg.aug.flip is False
    root = Path(__file__).resolve().parents[1] / "recipes"
    r = load_recipe(root / "default.toml")
    assert isinstance(r, Recipe) and r.distill.student.arch == "fer_vgg"
    from optimize.prune import PruneConfig

    for f in root.glob("*.toml"):
        if f.name.startswith("teacher"):
            cfgio.load_toml(TeacherConfig, f)
        elif f.name.startswith("prune"):
            cfgio.load_toml(PruneConfig, f)
        else:
            load_recipe(f)


def test_partial_nested_table_keeps_the_parents_defaults() -> None:
    from optimize.distill import DistillConfig

    default = DistillConfig()
    cfg = cfgio.from_dict(DistillConfig, {"student": {"mean": 0.4}})
    assert cfg.student.mean == 0.4
    assert cfg.student.model_kwargs == default.student.model_kwargs  # not ModelConfig's own empty default
