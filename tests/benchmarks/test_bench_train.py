"""benchmarks/bench_train.py times the trainer's full step per setting, with the share of the input pipeline in it,
and takes a recipe's [aug] table when asked."""

from __future__ import annotations

import json

from benchmarks import bench_train as bt


def test_each_layout_gets_a_row_with_its_throughput_input_share_and_warm_up(tmp_path, capsys):
    recipe = tmp_path / "r.toml"
    recipe.write_text("[aug]\ncrop = 0.9\nerase_p = 1.0\n")
    assert bt.main(["--arch", "fer_vgg:8-8-8-8", "--precision", "fp32", "--layout", "channels_last",
                    "--layout", "contiguous", "--seconds", "0.2", "--batch", "8", "--aug-from", str(recipe)]) == 0
    out = capsys.readouterr().out
    rows = json.loads(out.strip().splitlines()[-1])["rows"]
    assert [(r["mode"], r["layout"]) for r in rows] == [("eager", "channels_last"), ("eager", "contiguous")]
    for r in rows:
        assert r["img_per_s"] > 0 and r["compile_s"] > 0
        assert 0 < r["augment_share"] < 1  # the input pipeline is part of a step, never all of it
    assert "| eager, contiguous |" in out


def test_a_recipes_aug_table_reaches_the_steps(tmp_path, monkeypatch, capsys):
    recipe = tmp_path / "r.toml"
    recipe.write_text("[aug]\ncrop = 0.9\nrotation = 3.0\n")
    seen = []
    monkeypatch.setattr(bt, "time_steps", lambda *a, aug=None, **k: seen.append(aug) or
                        {"img_per_s": 1.0, "augment_share": 0.1, "compile_s": 1.0})
    assert bt.main(["--arch", "fer_vgg:8-8-8-8", "--precision", "fp32", "--aug-from", str(recipe)]) == 0
    assert len(seen) == 1 and seen[0].crop == 0.9 and seen[0].rotation == 3.0
    # a variant recipe's [aug] is its base's with its own keys over it, as the stages read it
    variant = tmp_path / "v.toml"
    variant.write_text('extends = "r.toml"\n[aug]\nrotation = 7.0\n')
    assert bt.main(["--arch", "fer_vgg:8-8-8-8", "--precision", "fp32", "--aug-from", str(variant)]) == 0
    assert seen[1].crop == 0.9 and seen[1].rotation == 7.0
    # a bad table is the recipe's one-line error, before any timing
    variant.write_text("[aug]\nrotaton = 7.0\n")
    assert bt.main(["--arch", "fer_vgg:8-8-8-8", "--precision", "fp32", "--aug-from", str(variant)]) == 2
    assert "rotaton" in capsys.readouterr().err and len(seen) == 2
