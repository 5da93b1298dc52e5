from __future__ import annotations

from pathlib import Path

import pytest

from ferry import config as cfgio
from pipeline.run import Recipe, load_recipe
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
    root = Path(__file__).resolve().parents[2] / "recipes"
    r = load_recipe(root / "default.toml")
    assert isinstance(r, Recipe) and r.distill.student.arch == "fer_vgg"
    from optimize.distill import DistillConfig
    from optimize.prune import PruneConfig

    for f in root.glob("*.toml"):  # each stage's own recipes by prefix, the pipeline's recipes otherwise
        if f.name.startswith("teacher"):
            cfgio.load_toml(TeacherConfig, f)
        elif f.name.startswith("student"):
            cfgio.load_toml(DistillConfig, f)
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


def test_changing_the_arch_drops_the_old_archs_model_kwargs() -> None:
    from optimize.distill import DistillConfig

    cfg = cfgio.from_dict(DistillConfig, {"student": {"arch": "mobilenetv3_small_100"}})
    assert cfg.student.arch == "mobilenetv3_small_100" and cfg.student.model_kwargs == {}
    cfg.student.build()  # timm accepts it (the fer_vgg widths made it raise)
    same = cfgio.from_dict(DistillConfig, {"student": {"arch": "fer_vgg"}})  # the same arch keeps its kwargs
    assert same.student.model_kwargs == DistillConfig().student.model_kwargs
    given = cfgio.from_dict(DistillConfig, {"student": {"arch": "fer_resnet", "model_kwargs": {"widths": [8, 16]}}})
    assert given.student.model_kwargs == {"widths": [8, 16]}


# ------------------------------------------------------------------------ reading files
@pytest.mark.parametrize("make, fragment", [
    (lambda d: d / "nope.toml", "nope.toml: no such file"),
    (lambda d: d, "is a folder, expected a TOML file"),
    (lambda d: _write(d / "bad.toml", "[loop\nepochs = 3\n"), "bad.toml: invalid TOML"),
    (lambda d: _write(d / "bin.toml", b"\xff\xfe\x00"), "bin.toml: not UTF-8 text"),
], ids=["missing", "folder", "invalid", "binary"])
def test_read_toml_errors_name_the_file_in_one_line(tmp_path: Path, make, fragment) -> None:
    with pytest.raises(cfgio.ConfigError, match=fragment) as e:
        cfgio.read_toml(make(tmp_path))
    assert "\n" not in str(e.value) and e.value.__cause__ is None  # one line, no chained decoder traceback


def _write(path: Path, content: str | bytes) -> Path:
    (path.write_bytes if isinstance(content, bytes) else path.write_text)(content)
    return path


# ------------------------------------------------------------------------ a variant file: extends
def test_extends_lays_the_variant_over_its_base(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    _write(tmp_path / "base.toml", 'name = "base"\n[loop]\nepochs = 300\nlr = 2e-3\n[aug]\ncrop = 0.9\nflip = true\n')
    _write(tmp_path / "sub" / "mid.toml", 'extends = "../base.toml"\nname = "mid"\n[loop]\nepochs = 80\n')
    _write(tmp_path / "sub" / "top.toml", 'extends = "mid.toml"\n[aug]\nflip = false\n')
    assert cfgio.read_toml(tmp_path / "sub" / "mid.toml") == {
        "name": "mid", "loop": {"epochs": 80, "lr": 2e-3}, "aug": {"crop": 0.9, "flip": True}}
    # a chain: each path is relative to the file that names it; a table is merged key by key
    assert cfgio.read_toml(tmp_path / "sub" / "top.toml") == {
        "name": "mid", "loop": {"epochs": 80, "lr": 2e-3}, "aug": {"crop": 0.9, "flip": False}}
    cfg = cfgio.config_from_args(TeacherConfig, str(tmp_path / "sub" / "mid.toml"), ["loop.lr=1e-3"])
    assert (cfg.name, cfg.loop.epochs, cfg.loop.lr, cfg.aug.crop) == ("mid", 80, 1e-3, 0.9)  # --set goes on top


def test_extends_a_changed_arch_drops_the_bases_model_kwargs(tmp_path: Path) -> None:
    _write(tmp_path / "base.toml", '[model]\narch = "fer_resnet"\nmodel_kwargs = { widths = [8, 16], depth = 1 }\n')
    _write(tmp_path / "same.toml", 'extends = "base.toml"\n[model]\nmodel_kwargs = { widths = [16, 32] }\n')
    _write(tmp_path / "other.toml", 'extends = "base.toml"\n[model]\narch = "fer_vgg"\n')
    # an inline table merges like a table; a list in it is replaced whole
    assert cfgio.read_toml(tmp_path / "same.toml")["model"]["model_kwargs"] == {"widths": [16, 32], "depth": 1}
    assert cfgio.load_toml(TeacherConfig, tmp_path / "other.toml").model == TeacherConfig().model  # fer_vgg's own


@pytest.mark.parametrize("files, fragment", [
    ({"a.toml": 'extends = "b.toml"\n', "b.toml": 'extends = "a.toml"\n'}, r"makes a cycle \(.*a\.toml -> .*b\.toml "
                                                                             r"-> .*a\.toml\)"),
    ({"a.toml": 'extends = "a.toml"\n'}, "makes a cycle"),
    ({"a.toml": 'extends = "gone.toml"\n'}, r"a\.toml: extends = 'gone\.toml': .*gone\.toml: no such file"),
    ({"a.toml": 'extends = 3\n'}, r"a\.toml: extends must be a file name .* got 3"),
    ({"a.toml": 'extends = "b.toml"\n', "b.toml": "[loop\n"}, r"a\.toml: extends = 'b\.toml': .*b\.toml: invalid TOML"),
], ids=["cycle", "self", "missing-base", "not-a-name", "bad-base"])
def test_extends_errors_name_the_file_and_the_base(tmp_path: Path, files: dict, fragment: str) -> None:
    for name, text in files.items():
        _write(tmp_path / name, text)
    with pytest.raises(cfgio.ConfigError, match=fragment) as e:
        cfgio.read_toml(tmp_path / "a.toml")
    assert "\n" not in str(e.value)


def test_origins_name_the_nearest_file_of_the_chain_that_gives_each_key(tmp_path: Path, capsys) -> None:
    (tmp_path / "sub").mkdir()
    base = _write(tmp_path / "base.toml", 'name = "base"\n[loop]\nepochs = 300\nlr = 2e-3\n[aug]\ncrop = 0.9\n')
    mid = _write(tmp_path / "sub" / "mid.toml", 'extends = "../base.toml"\nname = "mid"\n[loop]\nepochs = 80\n')
    top = _write(tmp_path / "sub" / "top.toml", 'extends = "mid.toml"\n[aug]\ncrop = 0.8\n')
    assert [p.resolve() for p in cfgio.extends_chain(top)] == [top.resolve(), mid.resolve(), base.resolve()]
    got = {k: (v, f.resolve()) for k, (v, f) in cfgio.origins(top).items()}
    assert got == {"name": ("mid", mid.resolve()), "loop.epochs": (80, mid.resolve()),
                   "loop.lr": (2e-3, base.resolve()), "aug.crop": (0.8, top.resolve())}
    assert cfgio.show_main([str(top)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"# {top} <- ") and lines[0].endswith("base.toml")
    by_key = {ln.split("=")[0].strip(): ln for ln in lines[1:]}
    assert by_key["aug.crop"].endswith("= 0.8")  # the file's own key: no origin mark
    assert by_key["loop.lr"].endswith("base.toml") and "= 0.002" in by_key["loop.lr"]
    # a bad chain is the one-line ConfigError, exit 2
    _write(tmp_path / "bad.toml", 'extends = "gone.toml"\n')
    assert cfgio.show_main([str(tmp_path / "bad.toml")]) == 2
    assert "gone.toml: no such file" in capsys.readouterr().err


def test_shipped_variant_recipes_are_their_base_with_only_their_own_keys_changed() -> None:
    """Each variant recipe resolves to its base with exactly the keys it gives changed, nothing else (that the
    running ResNet's variant still gives its kept state's config is tests/optimize/test_state.py's check)."""
    root = Path(__file__).resolve().parents[2] / "recipes"
    got = {n: cfgio.read_toml(root / f"{n}.toml") for n in
           ("teacher_resnet32_crop80", "teacher_vgg48_crop300_decay137", "fer2013_ens_context60_fast90_kd")}
    base = cfgio.read_toml(root / "teacher_resnet32_crop300.toml")
    assert got["teacher_resnet32_crop80"] == {**base, "name": "fer_resnet_w32.crop80.fer2013",
                                              "loop": {**base["loop"], "epochs": 80, "val_tta": "none"}}
    assert base["loop"]["val_tta"] == "tencrop"  # the base picks its epoch by ten-crop; the 80-epoch run as it ran
    base = cfgio.read_toml(root / "teacher_vgg48_crop300.toml")
    assert got["teacher_vgg48_crop300_decay137"] == {
        **base, "name": "fer_vgg_w48.crop300.decay137.fer2013",
        "model": {**base["model"], "pretrained": "models/reference/fer_vgg_w48.crop300.e137.fer2013.safetensors"},
        "loop": {**base["loop"], "epochs": 40, "lr": 1.15e-3, "warmup_epochs": 1.0, "patience": 1000}}
    base = cfgio.read_toml(root / "fer2013_ens_context60_fast_kd.toml")
    assert got["fer2013_ens_context60_fast90_kd"] == {
        **base, "out_dir": "artifacts/fer2013_ens_context60_fast90_kd",
        "distill": {**base["distill"], "name": "fer_vgg_w48.fer2013.pruned30.ens3kd.context60.pruned12.kd25",
                    "loop": {**base["distill"]["loop"], "epochs": 25}},
        "prune": {**base["prune"], "name": "fer_vgg_w48.fer2013.pruned30.ens3kd.context60.pruned12r5",
                  "ratio": 0.125, "steps": 1}}


# ------------------------------------------------------------------------ the recipe's stage tables
@pytest.mark.parametrize("toml, fragment", [
    ('[prune]\nratio = "half"\n', r"prune\.ratio: expected a number"),
    ("[prune]\nratoi = 0.3\n", r"prune: unknown key\(s\) \['ratoi'\]"),
    ("[prune]\nratio = 1.5\n", "ratio must be in"),
    ("[prune.loop]\nepochz = 1\n", r"prune\.loop: unknown key\(s\) \['epochz'\]"),
    ("[export]\nopset = 13\n", "opset must be >= 17"),
    ("[export]\nparity_n = 1.5\n", r"export\.parity_n: expected an integer"),
    ("[quantize]\ncalib_nn = 3\n", r"quantize: unknown key\(s\) \['calib_nn'\]"),
    ('[quantize]\ntarget = "sse2"\n', "target must be 'host' or one of"),
    ('[quantize]\nper_channel = "yes"\n', r"quantize\.per_channel: expected true/false"),
    ('stages = ["distill", "bake"]\n', "unknown stage"),
    ("[distill]\ntemperature = 0\n", "temperature must be > 0"),
], ids=["ratio-half", "prune-typo", "ratio-range", "prune-loop-typo", "opset", "parity_n-float", "quantize-typo",
        "target", "per_channel-str", "stage", "distill-T"])
def test_recipe_stage_tables_are_checked_when_it_loads(tmp_path: Path, toml: str, fragment: str) -> None:
    f = _write(tmp_path / "recipe.toml", toml)
    with pytest.raises(cfgio.ConfigError, match=fragment) as e:
        load_recipe(f)
    assert str(f) in str(e.value)  # the error names the file


def test_recipe_stage_tables_are_typed() -> None:
    from export.onnx_export import ExportConfig
    from export.quantize import QuantizeConfig
    from optimize.prune import PruneConfig

    r = load_recipe(Path(__file__).resolve().parents[2] / "recipes" / "default.toml", ["prune.ratio=0.25"])
    assert isinstance(r.prune, PruneConfig) and r.prune.ratio == 0.25 and r.prune.steps == 1
    assert isinstance(r.export, ExportConfig) and r.export.parity_n == 128
    assert isinstance(r.quantize, QuantizeConfig) and r.quantize.fallback_k == 1


@pytest.mark.parametrize("key, value", [("loop.lr", "inf"), ("loop.weight_decay", "nan"), ("temperature", "-inf"),
                                        ("aug.rotation", "nan")])
def test_non_finite_numbers_in_a_config_are_refused(tmp_path, key, value) -> None:
    """TOML spells inf and nan; they passed validation and crashed at training step 1."""
    from optimize.distill import DistillConfig

    table, _, leaf = key.rpartition(".")
    text = (f"[{table}]\n" if table else "") + f"{leaf} = {value}\n"
    (tmp_path / "c.toml").write_text(text)
    with pytest.raises(cfgio.ConfigError, match="not a finite number"):
        cfgio.config_from_args(DistillConfig, str(tmp_path / "c.toml"), [])
