from __future__ import annotations

from pathlib import Path

import onnx
import pytest

from ferry import config as cfgio
from ferry import synthetic
from ferry.pipeline import Recipe, run
from models.artifact import Artifact


def _tiny_recipe(tmp_path: Path, root: Path) -> Recipe:
    tiny = {"widths": [8, 16], "depth": 1}
    loop = {"epochs": 1, "batch_size": 32, "threads": 1}
    d = {
        "out_dir": str(tmp_path / "run"),
        "teacher": {"name": "t", "model": {"arch": "fer_vgg", "model_kwargs": tiny}, "loop": loop,
                    "data": {"source": str(root)}},
        "distill": {"name": "s", "student": {"arch": "fer_vgg", "model_kwargs": tiny}, "loop": loop,
                    "cache_dir": str(tmp_path / "cache"), "data": {"source": str(root)}},
        "prune": {"ratio": 0.5, "steps": 1, "recovery_epochs": 1, "cache_dir": str(tmp_path / "cache"),
                  "loop": {"batch_size": 32, "threads": 1}},
        "export": {"parity_n": 16},
        "quantize": {"calib_n": 32, "eval_n": 16, "sensitivity_n": 8, "bench_runs": 5, "bench_warmup": 2,
                     "min_agreement": 0.0},
    }
    return cfgio.from_dict(Recipe, d)


def test_recipe_chains_every_stage_with_lineage(tmp_path: Path) -> None:
    root = synthetic.generate(tmp_path / "emb", train_per_class=10, test_per_class=3)
    arts = run(_tiny_recipe(tmp_path, root))
    assert list(arts) == ["teacher", "distill", "prune", "export", "quantize"]
    int8 = Artifact.load(arts["quantize"].path)
    assert [e["stage"] for e in int8.lineage] == ["teacher", "student", "pruned", "onnx"]
    chain = [arts[k].sha256 for k in ("teacher", "distill", "prune", "export")]
    assert [e["sha256"] for e in int8.lineage] == chain
    assert int8.path.suffix == ".onnx"
    onnx.checker.check_model(str(int8.path))
    assert arts["prune"].metrics["params"] < arts["distill"].metrics["params"]


def test_unknown_stage_is_refused() -> None:
    with pytest.raises(cfgio.ConfigError, match="unknown stage"):
        cfgio.from_dict(Recipe, {"stages": ["distill", "bake"]})
