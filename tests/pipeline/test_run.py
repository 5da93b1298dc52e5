from __future__ import annotations

import os
from pathlib import Path

import onnx
import pytest

from ferry import config as cfgio
from ferry import synthetic
from pipeline import run as pipeline
from pipeline.run import Recipe, recipe_from_dict, run, stage_configs
from models.artifact import Artifact


def _tiny_recipe(tmp_path: Path, root: Path) -> Recipe:
    return recipe_from_dict(_tiny_dict(tmp_path, root))


def _tiny_dict(tmp_path: Path, root: Path) -> dict:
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
    return d


@pytest.mark.slow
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
    # the int8 record says where its calibration faces came from: quantizing its parent again with that config,
    # outside the pipeline (no prepared faces handed over), gives the same bytes
    from export.quantize import QuantizeConfig, quantize

    cfg = cfgio.from_dict(QuantizeConfig, int8.config, "the int8 record")
    assert (cfg.calib_split, cfg.calib_source) == ("train", str(root))
    assert quantize(arts["export"], cfg, tmp_path / "again").sha256 == int8.sha256


@pytest.mark.slow
def test_distil_into_the_pruned_net_trains_through_every_stage(tmp_path: Path) -> None:
    """``stages = ["prune", "distill", ...]``: the teacher is pruned (KD recovery), then distilled into; the student
    keeps the pruned graph (same parameter count, reloadable from its card) and the int8's lineage runs
    teacher → pruned → student → onnx."""
    from models import checkpoint

    root = synthetic.generate(tmp_path / "emb", train_per_class=10, test_per_class=3)
    r = recipe_from_dict({**_tiny_dict(tmp_path, root), "stages": ["prune", "distill", "export", "quantize"]})
    assert r.prune_first
    arts = run(r)
    assert list(arts) == ["teacher", "prune", "distill", "export", "quantize"]
    int8 = Artifact.load(arts["quantize"].path)
    assert [e["stage"] for e in int8.lineage] == ["teacher", "pruned", "student", "onnx"]
    assert [e["sha256"] for e in int8.lineage] == [arts[k].sha256 for k in ("teacher", "prune", "distill",
                                                                               "export")]
    assert arts["prune"].metrics["params"] < arts["teacher"].metrics["params"]
    assert arts["distill"].metrics["params"] == arts["prune"].metrics["params"]
    assert arts["distill"].config["init_checkpoint"] == str(arts["prune"].path)
    model, card = checkpoint.load_model(arts["distill"].path)  # the pruned widths travel in the student's card
    assert checkpoint.PRUNING_KEY in card
    assert sum(p.numel() for p in model.parameters()) == arts["distill"].metrics["params"]


@pytest.mark.slow
def test_a_users_own_timm_convnext_teaches_through_the_cache(tmp_path: Path) -> None:
    """The path of a user with a fine-tuned ConvNeXt (issue 20): their timm state dict (here random weights with a
    10-class head, saved as .safetensors) -> [teacher] model.pretrained -> teacher (head replaced, fine-tuned) ->
    the logit cache -> a ferry student. Tiny dims and 32 px: the path, not the accuracy."""
    import torch
    from safetensors.torch import save_file

    from models import registry

    root = synthetic.generate(tmp_path / "emb", train_per_class=10, test_per_class=3)
    kw = {"depths": [1, 1, 1, 1], "dims": [8, 16, 32, 64]}
    torch.manual_seed(0)
    src = registry.build("convnext_tiny", num_classes=10, in_chans=3, depths=(1, 1, 1, 1), dims=(8, 16, 32, 64))
    weights = tmp_path / "my_finetuned_convnext.safetensors"
    save_file({k: v.contiguous() for k, v in src.state_dict().items()}, str(weights))
    r = _tiny_recipe(tmp_path, root)
    d = {"out_dir": r.out_dir, "stages": ["distill"],
         "teacher": {"name": "convnext_tiny.mine", "data": {"source": str(root)},
                     "model": {"arch": "convnext_tiny", "model_kwargs": kw, "input_size": 32,
                               "pretrained": str(weights)},
                     "loop": {"epochs": 1, "batch_size": 16, "threads": 1}},
         "distill": {"name": "s", "student": {"arch": "fer_vgg", "model_kwargs": {"widths": [8, 16], "depth": 1}},
                     "loop": {"epochs": 1, "batch_size": 32, "threads": 1}, "cache_dir": str(tmp_path / "cache"),
                     "data": {"source": str(root)}}}
    arts = run(recipe_from_dict(d))
    teacher, student = arts["teacher"], arts["distill"]
    rec = teacher.metrics["pretrained"]
    assert rec["format"] == "timm" and rec["reinitialised"] == ["head.fc.bias", "head.fc.weight"]
    assert student.lineage[0]["sha256"] == teacher.sha256 and student.lineage[0]["stage"] == "teacher"
    assert any((tmp_path / "cache").rglob("*")), "the teacher's logits were cached for the student"
    assert student.metrics["test"]["n"] == 21


def test_unknown_stage_is_refused() -> None:
    with pytest.raises(cfgio.ConfigError, match="unknown stage"):
        cfgio.from_dict(Recipe, {"stages": ["distill", "bake"]})


@pytest.mark.parametrize("stages, fragment", [
    (["distill", "distill"], "listed twice"),
    (["export", "distill"], "out of order"),
    (["distill", "quantize", "export"], "out of order"),
])
def test_stages_listed_twice_or_out_of_order_are_refused(stages, fragment) -> None:
    with pytest.raises(cfgio.ConfigError, match=fragment):
        cfgio.from_dict(Recipe, {"stages": stages})


def test_the_training_stages_run_in_the_order_listed() -> None:
    assert cfgio.from_dict(Recipe, {"stages": ["prune", "distill", "export", "quantize"]}).prune_first
    assert not cfgio.from_dict(Recipe, {"stages": ["distill", "prune", "export"]}).prune_first
    assert not cfgio.from_dict(Recipe, {"stages": ["prune", "export"]}).prune_first  # prune alone: the teacher


def _wired_run(tmp_path: Path, monkeypatch, stages: list[str], init: str = "",
               prune_from: str = "") -> tuple[dict, list]:
    """``run`` with distill and prune replaced by recorders (no training): what each stage got as input."""
    from dataclasses import replace

    root = synthetic.generate(tmp_path / "emb", train_per_class=2, test_per_class=1)
    teacher = Artifact.create(name="t", stage="teacher", path=_file(tmp_path / "t.safetensors"), config={},
                              preprocessing={})
    teacher.save()
    for name, path in (("init", init), ("committed", prune_from)):
        if path:
            Artifact.create(name=name, stage="student", path=_file(tmp_path / path), config={},
                            preprocessing={}).save()
    calls = []

    def fake_distill(src, cfg, out_dir, prepared=None):
        calls.append(("distill", src.name, cfg.init_checkpoint, cfg.teacher))
        art = Artifact.create(name="s", stage="student", path=_file(Path(out_dir) / "s.safetensors"), config={},
                              preprocessing={}, parent=src)
        art.save()
        return art

    def fake_prune(src, cfg, out_dir, teacher=None, prepared=None):
        calls.append(("prune", src.name, getattr(teacher, "name", None)))
        art = Artifact.create(name=f"{src.name}.p", stage="pruned", path=_file(Path(out_dir) / "p.safetensors"),
                              config={}, preprocessing={}, parent=src)
        art.save()
        return art

    monkeypatch.setattr(pipeline, "distill", fake_distill)
    monkeypatch.setattr(pipeline, "prune", fake_prune)
    monkeypatch.chdir(tmp_path)  # the recipe's paths are relative, as the committed recipes' are
    r = recipe_from_dict({"out_dir": "run", "teacher_checkpoint": "t.safetensors",
                          "stages": stages, "distill": {"data": {"source": str(root)}}})
    if init:
        r = replace(r, distill=replace(r.distill, init_checkpoint=init))
    if prune_from:
        r = replace(r, prune_from=prune_from)
    return run(r), calls


def _file(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(path.name.encode())
    return path


def test_prune_first_prunes_the_init_checkpoint_then_distils_the_teacher_into_it(tmp_path: Path,
                                                                                  monkeypatch) -> None:
    arts, calls = _wired_run(tmp_path, monkeypatch, ["prune", "distill"], init="init.safetensors")
    # the distil stage's paths stay relative (its resume fingerprint holds them: a later session's worktree differs)
    assert calls == [("prune", "init", "t"), ("distill", "init.p", "run/pruned/p.safetensors", "t.safetensors")]
    assert list(arts) == ["teacher", "prune", "distill"]
    # the student's weights descend from the pruned net, which descends from the init checkpoint
    assert [e["name"] for e in arts["distill"].lineage] == ["init", "init.p"]


def test_prune_first_without_an_init_checkpoint_prunes_the_teacher(tmp_path: Path, monkeypatch) -> None:
    arts, calls = _wired_run(tmp_path, monkeypatch, ["prune", "distill"])
    assert [c[:2] for c in calls] == [("prune", "t"), ("distill", "t.p")]
    assert calls[1][2] == "run/pruned/p.safetensors" and arts["prune"].path == tmp_path / "run/pruned/p.safetensors"


def test_distill_then_prune_prunes_the_student(tmp_path: Path, monkeypatch) -> None:
    arts, calls = _wired_run(tmp_path, monkeypatch, ["distill", "prune"], init="init.safetensors")
    assert calls == [("distill", "t", "init.safetensors", ""), ("prune", "s", "t")]
    assert list(arts) == ["teacher", "distill", "prune"]


def test_prune_from_prunes_a_committed_net_with_no_stage_before_it(tmp_path: Path, monkeypatch) -> None:
    arts, calls = _wired_run(tmp_path, monkeypatch, ["prune"], prune_from="committed.safetensors")
    assert calls == [("prune", "committed", "t")]  # the recipe's teacher still teaches the recovery
    assert list(arts) == ["teacher", "prune"]
    assert [e["name"] for e in arts["prune"].lineage] == ["committed"]  # the pruned net descends from it


def test_prune_from_then_distill_distils_into_the_pruned_committed_net(tmp_path: Path, monkeypatch) -> None:
    arts, calls = _wired_run(tmp_path, monkeypatch, ["prune", "distill"], prune_from="committed.safetensors")
    assert calls == [("prune", "committed", "t"),
                     ("distill", "committed.p", "run/pruned/p.safetensors", "t.safetensors")]
    assert [e["name"] for e in arts["distill"].lineage] == ["committed", "committed.p"]


@pytest.mark.parametrize("d, fragment", [
    ({"stages": ["distill", "export"], "prune_from": "x.safetensors"}, "has no prune"),
    ({"stages": ["distill", "prune"], "prune_from": "x.safetensors"}, "both name the net to prune"),
    ({"stages": ["prune", "distill"], "prune_from": "x.safetensors",
      "distill": {"init_checkpoint": "y.safetensors"}}, "keep one"),
])
def test_prune_from_that_another_key_contradicts_is_refused(d, fragment) -> None:
    with pytest.raises(cfgio.ConfigError, match=fragment):
        recipe_from_dict(d)


def test_later_stages_inherit_the_recipes_data_and_cache_epochs() -> None:
    r = recipe_from_dict({"distill": {"cache_epochs": 3, "loop": {"epochs": 7}}})
    p, e, q = stage_configs(r, "/data/fer2013")
    assert p.data.source == e.parity_source == q.calib_source == "/data/fer2013"
    assert p.cache_epochs == 3  # the distill cache's epochs, so prune reuses its teacher logits
    assert stage_configs(recipe_from_dict({"distill": {"loop": {"epochs": 7}}}), "d")[0].cache_epochs == 7
    own = recipe_from_dict({"prune": {"cache_epochs": 2, "data": {"source": "/p"}},
                                   "export": {"parity_source": "/e"}, "quantize": {"calib_source": "/q"}})
    p, e, q = stage_configs(own, "/data")
    assert (p.cache_epochs, p.data.source, e.parity_source, q.calib_source) == (2, "/p", "/e", "/q")
    assert own.prune.ratio == p.ratio and own.quantize.calib_n == q.calib_n  # nothing else changes


def test_quantize_calibrates_on_the_distill_training_slice_key_by_key() -> None:
    """``[quantize.calib_data]`` takes the keys it does not set from ``[distill]``'s data (the shared ``[data]``
    included), never its source (that is ``calib_source``), so the int8 record names its calibration slice."""
    from dataclasses import replace

    r = recipe_from_dict({"data": {"val_fraction": 0.2, "source": "/d"}, "distill": {"data": {"seed": 3}}})
    assert r.quantize.calib_split == "train"
    assert r.quantize.calib_data == replace(r.distill.data, source="") and r.quantize.calib_data.seed == 3
    own = recipe_from_dict({"distill": {"data": {"seed": 3, "val_fraction": 0.2}},
                            "quantize": {"calib_data": {"seed": 0}}})
    assert (own.quantize.calib_data.seed, own.quantize.calib_data.val_fraction) == (0, 0.2)
    with pytest.raises(cfgio.ConfigError, match="calib_source"):
        recipe_from_dict({"quantize": {"calib_data": {"source": "/x"}}})


def test_prune_takes_the_distill_caches_tta_aug_split_and_seed() -> None:
    """So that recovery reads the logits distill cached (the cache key holds all four), unless prune sets its own."""
    d = {"teacher_tta": "flip", "data": {"drop_conflicts": True, "val_fraction": 0.2},
         "aug": {"rotation": 15.0, "erase_p": 0.5}, "loop": {"seed": 3}}
    p = stage_configs(recipe_from_dict({"distill": d}), "/d")[0]
    assert p.teacher_tta == "flip" and p.aug.rotation == 15.0 and p.aug.erase_p == 0.5 and p.loop.seed == 3
    assert p.data.drop_conflicts and p.data.val_fraction == 0.2 and p.data.source == "/d"
    own = {"teacher_tta": "none", "aug": {"rotation": 5.0}, "data": {"val_fraction": 0.05}, "loop": {"seed": 9}}
    p = stage_configs(recipe_from_dict({"distill": d, "prune": own}), "/d")[0]
    assert (p.teacher_tta, p.aug.rotation, p.data.val_fraction, p.loop.seed) == ("none", 5.0, 0.05, 9)


def test_an_explicit_value_is_never_replaced_by_inheritance() -> None:
    """seed = 0 written in [prune.loop] stays 0 though [distill.loop] has seed 3 (0 is also the default); a data table
    equal to the defaults is the stage's own too."""
    d = {"distill": {"loop": {"seed": 3}, "data": {"val_fraction": 0.2}},
         "prune": {"loop": {"seed": 0}, "data": {"val_fraction": 0.1}}}
    p = stage_configs(recipe_from_dict(d), "/d")[0]
    assert p.loop.seed == 0 and p.data.val_fraction == 0.1
    p = stage_configs(recipe_from_dict({"distill": {"loop": {"seed": 3}}}), "/d")[0]
    assert p.loop.seed == 3  # unset: inherited, so recovery reads distill's cached logits


def test_shared_tables_reach_every_training_stage_key_by_key() -> None:
    r = recipe_from_dict({"loop": {"seed": 5, "threads": 2}, "aug": {"rotation": 7.0},
                          "data": {"drop_conflicts": True},
                          "teacher": {"loop": {"epochs": 9}}, "distill": {"loop": {"threads": 1}}})
    assert (r.teacher.loop.seed, r.teacher.loop.threads, r.teacher.loop.epochs) == (5, 2, 9)
    assert (r.distill.loop.seed, r.distill.loop.threads) == (5, 1)  # the stage's own key wins
    assert r.prune.loop.seed == 5 and r.prune.aug.rotation == 7.0 and r.prune.data.drop_conflicts
    assert r.teacher.aug.rotation == r.distill.aug.rotation == 7.0 and r.teacher.data.drop_conflicts
    with pytest.raises(cfgio.ConfigError, match="must be a table"):
        recipe_from_dict({"loop": 3})
    with pytest.raises(cfgio.ConfigError, match="unknown key"):
        recipe_from_dict({"loop": {"sed": 1}})


def _bad_recipe_cases():
    # (name, recipe TOML or None for a missing file, extra argv, message fragment); every one exits 2 untrained
    return [
        ("missing recipe", None, [], "no such file"),
        ("invalid TOML", "[distill\n", [], "invalid TOML"),
        ("ratio half", '[prune]\nratio = "half"\n', [], "prune.ratio: expected a number"),
        ("quantize typo", "[quantize]\ncalib_nn = 3\n", [], "unknown key(s) ['calib_nn']"),
        ("export bad value", "[export]\nopset = 11\n", [], "opset must be >= 17"),
        ("unknown stage", 'stages = ["bake"]\n', [], "unknown stage"),
        ("stages out of order", 'stages = ["export", "distill"]\n', [], "out of order"),
        ("prune first, broken init record",
         'stages = ["prune", "distill"]\n[distill]\ninit_checkpoint = "{tmp}/t.safetensors"\n', [],
         "no artifact record"),
        ("prune_from, broken record", 'stages = ["prune"]\nprune_from = "{tmp}/t.safetensors"\n', [],
         "no artifact record"),
        ("prune_from after distill", 'prune_from = "{tmp}/t.safetensors"\n', [], "both name the net to prune"),
        ("prune_from without prune", 'stages = ["distill"]\nprune_from = "{tmp}/t.safetensors"\n', [],
         "has no prune"),
        ("override without =", "", ["--set", "distill.loop"], "must look like key=value"),
        ("override typo", "", ["--set", "prune.ratoi=0.3"], "unknown key(s) ['ratoi']"),
        ("missing --data", "", ["--data", "{tmp}/no-such-fer2013"], "does not exist"),
        ("broken teacher record", 'teacher_checkpoint = "{tmp}/t.safetensors"\n', [], "no artifact record"),
        ("teacher checkpoint missing", 'teacher_checkpoint = "{tmp}/typo.safetensors"\n', [],
         "typo.safetensors does not exist; fix the path, or set train_teacher_if_missing = true"),
        ("out_dir is a file", 'out_dir = "{tmp}/t.safetensors"\n', [], "is a file"),
        ("resume-from missing", "", ["--resume-from", "{tmp}/kept"], "kept: no such folder; give the folder"),
        ("lr inf", "[distill.loop]\nlr = inf\n", [], "lr"),
        ("weight decay nan", "[distill.loop]\nweight_decay = nan\n", [], "weight_decay"),
        ("framing file missing", '[distill.aug]\nframing = "{tmp}/none.json"\nframing_p = 0.5\n', [],
         "is not a regular file"),
        ("framing_p without file", "[distill.aug]\nframing_p = 0.5\n", [], "framing_p > 0 needs framing"),
    ]


@pytest.mark.parametrize("name, toml, argv, fragment", _bad_recipe_cases(), ids=[c[0] for c in _bad_recipe_cases()])
def test_main_reports_bad_input_in_one_line_before_training(tmp_path: Path, monkeypatch, caplog, capsys,
                                                            name, toml, argv, fragment) -> None:
    def never(*a, **kw):
        raise AssertionError("a bad recipe must be refused before any stage runs")

    monkeypatch.setattr(pipeline, "run", never)
    (tmp_path / "t.safetensors").write_bytes(b"not a checkpoint")  # exists, but has no .artifact.json
    recipe = tmp_path / "recipe.toml"
    if toml is not None:
        recipe.write_text(toml.format(tmp=tmp_path))
    args = ["--recipe", str(recipe)] + [a.format(tmp=tmp_path) for a in argv]
    assert pipeline.main(args) == 2
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and fragment in errors[0] and "\n" not in errors[0], errors
    assert capsys.readouterr().out == ""


def test_a_missing_teacher_is_trained_only_when_the_recipe_says_so(tmp_path: Path, monkeypatch) -> None:
    seen = []
    monkeypatch.setattr(pipeline, "run", lambda r, resume_from=None: seen.append(r) or {})
    recipe = tmp_path / "r.toml"
    recipe.write_text(f'teacher_checkpoint = "{tmp_path}/later.safetensors"\ntrain_teacher_if_missing = true\n'
                      f'out_dir = "{tmp_path}/run"\n')
    assert pipeline.main(["--recipe", str(recipe)]) == 0 and seen[0].train_teacher_if_missing


def test_stop_by_a_stopped_stage_exits_75_and_a_bad_deadline_is_refused_before_anything(
        tmp_path: Path, monkeypatch, caplog, capsys) -> None:
    from ferry import deadline

    monkeypatch.delenv(deadline.ENV, raising=False)
    recipe = tmp_path / "r.toml"
    recipe.write_text(f'out_dir = "{tmp_path}/run"\n')
    seen = []

    def stopped(r):
        seen.append(os.environ.get(deadline.ENV))
        raise deadline.StopBy("distill: stopped before epoch 12 of 40 ...")

    monkeypatch.setattr(pipeline, "_run", stopped)
    assert pipeline.main(["--recipe", str(recipe), "--stop-by", "+2h"]) == deadline.EXIT_UNFINISHED
    assert seen and seen[0] is not None and "pipeline: distill: stopped before epoch 12" in caplog.text
    assert capsys.readouterr().out == ""
    monkeypatch.setattr(pipeline, "_run", lambda r: pytest.fail("ran with a bad --stop-by"))
    caplog.clear()
    assert pipeline.main(["--recipe", str(recipe), "--stop-by", "tonight"]) == 2
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and "--stop-by 'tonight': not a time" in errors[0]


@pytest.mark.parametrize("what", ["resume state", "busy folder"])
def test_errors_found_while_running_are_one_line_and_exit_1(tmp_path: Path, monkeypatch, caplog, capsys, what):
    from ferry.io import folder_lock
    from optimize.trainer import ResumeError

    recipe = tmp_path / "r.toml"
    recipe.write_text(f'out_dir = "{tmp_path}/run"\n')
    if what == "resume state":
        def spoiled(r):
            raise ResumeError(f"{tmp_path}/run/student/work/resume.safetensors: not a readable resume state")
        monkeypatch.setattr(pipeline, "_run", spoiled)
        assert pipeline.main(["--recipe", str(recipe)]) == 1
        fragment = "not a readable resume state"
    else:
        monkeypatch.setattr(pipeline, "_run", lambda r: pytest.fail("a second run into a busy folder ran"))
        with folder_lock(tmp_path / "run", "pipeline run"):
            assert pipeline.main(["--recipe", str(recipe)]) == 1
        fragment = "another pipeline run"
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and fragment in errors[0] and "\n" not in errors[0], errors
    assert capsys.readouterr().out == ""


@pytest.mark.slow
def test_profile_after_distill_on_the_embedded_default_names_what_would_ship(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture, caplog) -> None:
    """A fresh clone's second command: `nox -s profile` with no dataset measures on the embedded default the chain
    trained on, gates the machine's checks (accuracy on drawn faces is reported, not gated) and names the artifact
    that would ship; releasing from such a report is refused."""
    import json

    from export import release as release_mod
    from profiles import run as profile_run
    from profile_fixtures import write_profile

    root = synthetic.generate(tmp_path / "emb", train_per_class=10, test_per_class=3)
    run(_tiny_recipe(tmp_path, root))
    monkeypatch.delenv("FER2013_DIR", raising=False)
    monkeypatch.setattr(synthetic, "DEFAULT_DIR", root)
    out = tmp_path / "report"
    with caplog.at_level("INFO"):
        rc = profile_run.main(["--profile", str(write_profile(tmp_path / "fast.toml", floor=0.99)), "--search",
                               str(tmp_path / "run"), "--out", str(out)])
    assert rc == 0, caplog.text[-3000:]
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["embedded_default"] is True and last["release_candidate"] is not None
    assert "EMBEDDED DEFAULT" in caplog.text and "would ship " + last["release_candidate"]["name"] in caplog.text
    report = json.loads((out / "profile.json").read_text())
    rec = next(r for r in report["artifacts"] if r["name"] == last["release_candidate"]["name"])
    assert rec["accuracy"]["n"] == 21  # measured on the embedded test faces (3 per class)
    assert any("not gated" in w for w in rec["verdict"]["warnings"])  # a 0.99 floor would fail: reported only
    with pytest.raises(release_mod.ReleaseError, match="embedded default"):
        release_mod.release(out / "profile.json", tmp_path / "bundle")
