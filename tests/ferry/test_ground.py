"""The ground floor: the stage CLI helper (``ferry.config.stage_main``), the host record (``ferry.hostinfo``), the one
ONNX Runtime session setup (``ferry.ort``), and that the floors import nothing above them."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from ferry import config as cfgio
from ferry import hostinfo
from ferry.ort import session, session_options

REPO = Path(__file__).resolve().parents[2]


# ------------------------------------------------------------------------ stage_main
@dataclass(frozen=True)
class ToyConfig:
    n: int = 1
    name: str = ""

    def __post_init__(self) -> None:
        if self.n < 1:
            raise ValueError(f"ToyConfig: n must be >= 1, got {self.n}")


class ToyError(ValueError):
    pass


def _toy_main(argv, calls, tmp_path, raises=None, result="ok"):
    def load(path: str) -> str:
        if not Path(path).exists():
            raise ValueError(f"{path}: no artifact record")
        return f"loaded:{Path(path).name}"

    def stage(src, cfg, out_dir, teacher=None):
        calls.append((src, cfg, out_dir, teacher))
        if raises is not None:
            raise raises
        return None if result is None else {"out": str(out_dir), "n": cfg.n}

    return cfgio.stage_main(ToyConfig, stage, argv, prog="toy", description="a toy stage", out=str(tmp_path / "o"),
                            load=load, inputs=[cfgio.Input("--src", "input"),
                                               cfgio.Input("--teacher", "optional teacher", required=False)],
                            errors=(ToyError,), summary=lambda r: r)


def test_stage_main_runs_the_stage_and_prints_its_summary(tmp_path, capsys):
    (tmp_path / "a").write_text("x")
    (tmp_path / "t").write_text("x")
    (tmp_path / "c.toml").write_text('name = "from-file"\nn = 2\n')
    calls: list = []
    code = _toy_main(["--src", str(tmp_path / "a"), "--teacher", str(tmp_path / "t"), "--config",
                      str(tmp_path / "c.toml"), "--set", "n=5", "--out", str(tmp_path / "x")], calls, tmp_path)
    assert code == 0
    src, cfg, out, teacher = calls[0]
    assert (src, teacher, out) == ("loaded:a", "loaded:t", tmp_path / "x")
    assert cfg == ToyConfig(n=5, name="from-file")  # --set wins over the file, the file over the defaults
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == {"out": str(tmp_path / "x"), "n": 5}
    calls.clear()
    assert _toy_main(["--src", str(tmp_path / "a")], calls, tmp_path) == 0
    assert calls[0][3] is None and calls[0][2] == tmp_path / "o" and calls[0][1] == ToyConfig()


@pytest.mark.parametrize("argv, code, fragment", [
    (["--src", "{a}", "--set", "n=0"], 2, "n must be >= 1"),
    (["--src", "{a}", "--set", "m=3"], 2, "unknown key(s) ['m']"),
    (["--src", "{a}", "--set", "n=three"], 2, "n: expected an integer"),
    (["--src", "{a}", "--set", "n"], 2, "must look like key=value"),
    (["--src", "{a}", "--config", "{tmp}/none.toml"], 2, "none.toml: no such file"),
    (["--src", "{a}", "--config", "{tmp}/bad.toml"], 2, "bad.toml: invalid TOML"),
    (["--src", "{tmp}/missing"], 2, "missing: no artifact record"),
    (["--src", "{a}", "--teacher", "{tmp}/missing"], 2, "missing: no artifact record"),
], ids=["invalid value", "unknown key", "wrong type", "no =", "no config", "bad config", "no src", "no teacher"])
def test_stage_main_bad_input_is_one_line_and_exit_2_before_the_stage(tmp_path, caplog, capsys, argv, code, fragment):
    (tmp_path / "a").write_text("x")
    (tmp_path / "bad.toml").write_text("n = [\n")
    calls: list = []
    assert _toy_main([a.format(a=tmp_path / "a", tmp=tmp_path) for a in argv], calls, tmp_path) == code
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert calls == [] and len(errors) == 1 and fragment in errors[0] and "\n" not in errors[0], errors
    assert errors[0].startswith("toy: ") and capsys.readouterr().out == ""


def test_stage_main_maps_the_stages_typed_errors_to_exit_1(tmp_path, caplog, capsys):
    (tmp_path / "a").write_text("x")
    assert _toy_main(["--src", str(tmp_path / "a")], [], tmp_path, raises=ToyError("parity failed: 3 checks")) == 1
    assert "toy: parity failed: 3 checks" in caplog.text and capsys.readouterr().out == ""
    with pytest.raises(RuntimeError):  # anything else is a bug: it keeps its traceback
        _toy_main(["--src", str(tmp_path / "a")], [], tmp_path, raises=RuntimeError("bug"))
    assert _toy_main(["--src", str(tmp_path / "a")], [], tmp_path, result=None) == 0  # a torchrun rank > 0
    assert capsys.readouterr().out == ""


def test_stage_main_stop_by_reaches_the_stage_and_a_stopped_training_exits_75(tmp_path, caplog, capsys, monkeypatch):
    from ferry import deadline

    monkeypatch.delenv(deadline.ENV, raising=False)
    (tmp_path / "a").write_text("x")
    seen: list = []

    def stage(src, cfg, out_dir, teacher=None):
        seen.append(os.environ.get(deadline.ENV))
        raise deadline.StopBy("teacher: stopped before epoch 23 of 300 ...")

    def main(*argv: str, trains: bool = True) -> int:
        return cfgio.stage_main(ToyConfig, stage, ["--src", str(tmp_path / "a"), *argv], prog="toy",
                                description="a toy stage", out=str(tmp_path / "o"), load=str,
                                inputs=[cfgio.Input("--src", "input")], summary=lambda r: r, trains=trains)

    assert main("--stop-by", "+1h") == deadline.EXIT_UNFINISHED == 75 and capsys.readouterr().out == ""
    assert seen and abs(float(seen[0]) - (time.time() + 3600)) < 60  # the instant, resolved once by the CLI
    assert "toy: teacher: stopped before epoch 23" in caplog.text
    caplog.clear()
    seen.clear()
    assert main("--stop-by", "soon") == 2 and not seen
    assert "--stop-by 'soon': not a time" in caplog.text
    with pytest.raises(SystemExit):  # a stage that does not train has no --stop-by
        main("--stop-by", "+1h", trains=False)


@pytest.mark.parametrize("module, argv, fragment", [
    ("export.onnx_export", ["--src", "{tmp}/none.safetensors"], "no artifact record"),
    ("export.onnx_export", ["--src", "{tmp}/none.safetensors", "--set", "opset=11"], "opset must be >= 17"),
    ("export.quantize", ["--src", "{tmp}/none.onnx", "--set", "calib_n=0"], "calib_n must be >= 1"),
    ("export.quantize", ["--src", "{tmp}/none.onnx", "--set", 'calibration="kl"'], "calibration must be one of"),
    ("optimize.prune", ["--src", "{tmp}/none.safetensors", "--set", 'ratio="half"'], "ratio: expected a number"),
    ("optimize.prune", ["--src", "{tmp}/a.safetensors", "--teacher", "{tmp}/none.safetensors"], "no artifact record"),
], ids=["export-src", "export-opset", "quantize-calib_n", "quantize-calibration", "prune-ratio", "prune-teacher"])
def test_the_stage_clis_refuse_bad_input_with_exit_2(tmp_path, caplog, module, argv, fragment):
    import importlib

    from compress_helpers import tiny_artifact

    if "{tmp}/a.safetensors" in argv:
        tiny_artifact(tmp_path, name="a", widths=(8, 16), depth=1, steps=1)
    mod = importlib.import_module(module)
    assert mod.main([a.format(tmp=tmp_path) for a in argv]) == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and fragment in errors[0], errors


# ------------------------------------------------------------------------ hostinfo
def test_bf16_pays_only_with_bf16_units():
    assert hostinfo.bf16_pays(["avx2", "fma", "amx_bf16"])
    assert hostinfo.bf16_pays(["avx2", "avx512f", "avx512_bf16"])  # Zen 4: 2.0x fp32 (BENCHMARKS, 2026-12-24)
    assert not hostinfo.bf16_pays(["avx2", "fma"]) and not hostinfo.bf16_pays(["avx512f", "avx512_vnni"])


def test_isa_is_one_ordered_list():
    assert hostinfo.isa(["amx_int8", "foo", "avx2", "sse4_2", "avx512_vnni"]) == ["sse4_2", "avx2", "avx512_vnni",
                                                                                    "amx_int8"]
    assert len(set(hostinfo.ISA_FLAGS)) == len(hostinfo.ISA_FLAGS)
    for flag in ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8", "avx512_bf16"):  # what quantize needs
        assert flag in hostinfo.ISA_FLAGS


def test_cpu_id_names_the_first_cpus_family_and_model():
    block = ("processor\t: {n}\nvendor_id\t: AuthenticAMD\ncpu family\t: {f}\nmodel\t\t: {m}\n"
             "model name\t: AMD EPYC\nstepping\t: 0\nflags\t\t: fpu avx2\n\n")
    text = block.format(n=0, f=23, m=49) + block.format(n=1, f=25, m=17)  # "model name" alone is the same for both
    assert hostinfo.cpu_id(text) == "AuthenticAMD family 23 model 49 stepping 0"
    assert hostinfo.cpu_id("processor\t: 0\nmodel name\t: QEMU\n") is None  # no family: nothing made up
    real = hostinfo.cpu_id()
    assert real is None or " family " in real


def test_cpu_busy_counts_the_named_cpus_busy_columns():
    stat = ("cpu  900 10 300 5000 40 5 5 7 0 0\n"   # user nice system idle iowait irq softirq steal guest guest_nice
            "cpu0 400 0 100 2500 20 2 3 3 0 0\n"
            "cpu1 500 10 200 2500 20 3 2 4 0 0\n"
            "intr 12345\n\nctxt 99\n")
    hz = os.sysconf("SC_CLK_TCK")
    assert hostinfo.cpu_busy_s(stat=stat) == pytest.approx(1220 / hz)  # idle, iowait and steal are not busy
    assert hostinfo.cpu_busy_s([1], stat=stat) == pytest.approx(715 / hz)
    assert hostinfo.cpu_busy_s([0, 1], stat=stat) == pytest.approx(1220 / hz)
    assert hostinfo.cpu_busy_s([7], stat=stat) == 0
    real = hostinfo.cpu_busy_s()
    assert real is None or real > 0  # this host's /proc/stat, where there is one


def test_cpu_clock_counts_other_processes_not_its_own(monkeypatch):
    """3 busy CPU-seconds over 2 s of wall time, 1 of them this process's own: others used 1 CPU; its own work
    alone reads 0 (the load average would read it as load); unreadable busy time is None, not 0."""
    samples = iter([(10.0, 100.0, 5.0), (12.0, 103.0, 6.0)])
    monkeypatch.setattr(hostinfo.CpuClock, "_now", lambda self: next(samples))
    assert hostinfo.CpuClock([0, 1]).others() == pytest.approx(1.0)
    samples = iter([(10.0, 100.0, 5.0), (12.0, 103.0, 8.0)])  # all of it ours
    assert hostinfo.CpuClock([0, 1]).others() == 0.0
    samples = iter([(10.0, None, 5.0), (12.0, None, 8.0)])
    assert hostinfo.CpuClock().others() is None


def test_hardware_record():
    import torch

    hw = hostinfo.hardware()
    model, flags = hostinfo.cpu_model_and_flags()
    assert set(hw) == {"cpu", "isa", "cores", "torch_threads", "machine"}
    assert hw["cpu"] == model and hw["isa"] == hostinfo.isa(flags) and set(hw["isa"]) <= set(flags)
    assert hw["cores"] == os.cpu_count() and hw["torch_threads"] == torch.get_num_threads()
    json.dumps(hw)


def test_cpuinfo_is_read_once_and_each_caller_gets_its_own_list(monkeypatch) -> None:
    reads = []
    real = Path.read_text
    monkeypatch.setattr(Path, "read_text", lambda self, *a, **k: reads.append(str(self)) or real(self, *a, **k))
    hostinfo._cpuinfo.cache_clear()
    try:
        first = hostinfo.cpu_model_and_flags()
        first[1].append("not-a-flag")  # a caller's list is its own
        assert hostinfo.cpu_model_and_flags()[1] == first[1][:-1] and "not-a-flag" not in hostinfo.isa()
        hostinfo.cpu_id()  # the family/model come from the same read
        assert reads.count("/proc/cpuinfo") == (1 if Path("/proc/cpuinfo").exists() else 0)
    finally:
        hostinfo._cpuinfo.cache_clear()


# ------------------------------------------------------------------------ ort
def test_session_options_are_the_robots():
    import onnxruntime as ort

    so = session_options(3)
    assert (so.intra_op_num_threads, so.inter_op_num_threads) == (3, 1)
    assert so.execution_mode == ort.ExecutionMode.ORT_SEQUENTIAL
    assert so.graph_optimization_level == ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    assert session_options(1, optimize=False).graph_optimization_level == ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    with pytest.raises(ValueError, match="threads must be >= 1"):
        session_options(0)


def test_session_runs_a_model(tmp_path):
    import onnx
    from onnx import TensorProto, helper

    g = helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, 3])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [None, 3])])
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), str(tmp_path / "relu.onnx"))
    sess = session(tmp_path / "relu.onnx", threads=1)
    assert sess.get_providers() == ["CPUExecutionProvider"]
    out = sess.run(["y"], {"x": np.array([[-1.0, 0.0, 2.0]], np.float32)})[0]
    assert out.tolist() == [[0.0, 0.0, 2.0]]


# ------------------------------------------------------------------------ floors
LAYERS = r"""
import sys
import ferry.config, ferry.hostinfo, ferry.io, ferry.ort
above = sorted(m for m in sys.modules if m.split(".")[0] in ("models", "optimize", "export", "profiles", "ferry_robot")
               or m in ("torch", "onnx", "onnxruntime"))
assert not above, "the ground floor imports " + str(above)
import models.checkpoint
up = sorted(m for m in sys.modules if m.split(".")[0] in ("optimize", "export", "profiles"))
assert not up, "models.checkpoint imports " + str(up)
print("ok")
"""


def test_floors_import_nothing_above_them():
    proc = subprocess.run([sys.executable, "-c", LAYERS], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]


# ------------------------------------------------------------------------ the import graph of the whole tree
# README "Layers": each package's floor; a module imports its own package and the floors below, and the three stage
# packages (one floor) never import each other. Read from the source (ast), so every import counts, also the ones
# inside functions.
FLOORS = {"ferry_robot": 1, "ferry": 2, "models": 3, "optimize": 4, "export": 4, "profiles": 4, "pipeline": 5,
          "benchmarks": 6}


def _imports(path: Path):
    import ast

    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            yield from ((a.name, node.lineno) for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module, node.lineno


def layer_violations(root: Path = REPO) -> list[str]:
    bad = []
    for pkg, floor in FLOORS.items():
        for f in sorted((root / pkg).rglob("*.py")):
            for mod, line in _imports(f):
                top = mod.split(".")[0]
                if top in FLOORS and top != pkg and FLOORS[top] >= floor:
                    why = "another stage" if FLOORS[top] == floor else "a floor above"
                    bad.append(f"{f.relative_to(root)}:{line} imports {mod} ({why})")
    return bad


def test_every_import_in_the_tree_points_down_a_floor():
    assert layer_violations() == []


def test_the_tests_mirror_the_packages():
    """A package's tests are tests/<package>/test_<module>.py; only the cross-cutting ones (the README's commands,
    every stage CLI's bad input) sit at tests/."""
    tests = REPO / "tests"
    misplaced = []
    for f in sorted(tests.rglob("test_*.py")):
        rel = f.relative_to(tests)
        if rel.parts[0] == "fixtures":
            continue
        top = len(rel.parts) == 1 and rel.name in ("test_readme.py", "test_cli_bad_input.py")
        nested = len(rel.parts) == 2 and rel.parts[0] in FLOORS and (REPO / rel.parts[0]).is_dir()
        if not (top or nested):
            misplaced.append(str(rel))
    assert misplaced == []


def test_the_layer_check_catches_an_import_up_and_one_across(tmp_path):
    for pkg, text in (("ferry", "from models import registry\n"), ("export", "import profiles.gate\n"),
                      ("optimize", "def f():\n    from models import checkpoint\n"), ("models", "")):
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "m.py").write_text(text)
    assert layer_violations(tmp_path) == ["ferry/m.py:1 imports models (a floor above)",
                                          "export/m.py:1 imports profiles.gate (another stage)"]


def test_only_ferrys_own_names_are_installed():
    """site-packages gets `ferry` and `ferry_robot`, never generic top-level names such as `models` or `export`
    (the stages run from the checkout); the version is read from one place."""
    import tomllib

    from setuptools import find_packages

    py = tomllib.loads((REPO / "pyproject.toml").read_text())
    found = find_packages(where=str(REPO), include=py["tool"]["setuptools"]["packages"]["find"]["include"])
    assert {p.split(".")[0] for p in found} == {"ferry", "ferry_robot"}, found
    assert "models" not in py["tool"]["setuptools"].get("package-data", {})
    assert "version" in py["project"]["dynamic"] and "version" not in py["project"]
    assert py["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "ferry_robot.__version__"}
