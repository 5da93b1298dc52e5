"""The KD grid's choice of baseline and its table: each trial is paired with the recipe's own settings unless told
otherwise, and a paired difference is printed with its CI and p beside the plain accuracies."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from benchmarks import bench_kd_grid as bench


def _res() -> dict:
    trials = [{"trial": {"merge": m, "temperature": t}, "val_acc": acc, "best_epoch": 2, "train_wall_s": 800.0,
               "test_accuracy": 0.68, "checkpoint": f"{m}{t}.safetensors"}
              for (m, t), acc in ((("prob", "2"), 0.6916), (("prob", "4"), 0.6909), (("logit", "2"), 0.6927))]
    return {"command": "python benchmarks/bench_kd_grid.py --epochs 5", "date": "2026-12-18", "host": "AMD EPYC",
            "epochs": 5, "keys": ["merge", "temperature"], "overrides": ["distill.cache_epochs=5"], "trials": trials}


def test_the_baseline_is_the_recipes_own_settings_unless_named() -> None:
    res = _res()
    recipe = SimpleNamespace(distill=SimpleNamespace(merge="prob", temperature=4.0))  # "4" == 4.0
    assert bench.baseline_of(res, recipe, None)["trial"] == {"merge": "prob", "temperature": "4"}
    named = {"merge": "logit", "temperature": "2"}
    assert bench.baseline_of(res, recipe, named)["trial"] == named
    with pytest.raises(SystemExit, match="no finished trial"):
        bench.baseline_of(res, recipe, {"merge": "logit", "temperature": "4"})


def test_the_table_shows_each_paired_difference_with_its_ci_and_p() -> None:
    res = _res()
    res["baseline"], res["n_val"] = {"merge": "prob", "temperature": "4"}, 2871
    res["trials"][2]["paired"] = {"diff": 0.0018, "diff_ci98_low": -0.0061, "diff_ci98_high": 0.0097,
                                  "mcnemar_p": 0.71}
    res["start"] = {"val_acc": 0.69, "paired": {"diff": -0.0009, "diff_ci98_low": -0.01, "diff_ci98_high": 0.008,
                                                "mcnemar_p": 0.9}}
    md = bench.markdown(res)
    assert "| logit | 2 | 69.27 % | 2 | 800 | +0.18 pt [-0.61, +0.97] | 0.71 | 68.00 % |" in md
    assert "| prob | 2 | 69.16 % | 2 | 800 | — | — | 68.00 % |" in md  # not paired yet: said, not invented
    assert "| start | start | 69.00 % | 0 | 0 | -0.09 pt [-1.00, +0.80] | 0.9 | — |" in md
    assert "2871 validation faces" in md and md.index("logit") < md.index("| prob | 2 |")  # best val first
