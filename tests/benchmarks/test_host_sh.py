"""benchmarks/host.sh: the one place the shell benchmarks write the host their latency figures come from."""
import re
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SCRIPTS = ("bench_front.sh", "release_candidate.sh", "fast_candidate.sh")


def test_host_txt_names_the_cpu_its_isa_flags_and_the_date(tmp_path):
    out = tmp_path / "host.txt"
    subprocess.run(["bash", "-c", 'source benchmarks/host.sh && host_txt "$0"', str(out)], cwd=REPO, check=True,
                   capture_output=True)
    lines = out.read_text().splitlines()
    assert len(lines) == 3, lines
    assert lines[0].startswith("Model name:")
    cpuinfo = Path("/proc/cpuinfo").read_text()
    family = re.search(r"^cpu family\s*:\s*(\d+)", cpuinfo, re.M)
    if family:  # x86: the generation, which "AMD EPYC" alone does not name
        assert f" family {family.group(1)} model " in lines[0], lines[0]
    flags = set(lines[1].split())
    assert flags <= {"avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8"}
    assert ("avx2" in flags) == bool(re.search(r"\bavx2\b", cpuinfo))
    assert re.search(r"\b20\d\d\b", lines[2]) and "UTC" in lines[2]


def test_every_shell_benchmark_writes_its_host_through_host_sh():
    for name in SCRIPTS:
        text = (REPO / "benchmarks" / name).read_text()
        assert "source benchmarks/host.sh" in text and 'host_txt "$OUT/host.txt"' in text, name
        assert "lscpu" not in text, f"{name} writes its own host line: use host_txt"


def test_release_candidate_names_the_missing_run_and_writes_nothing(tmp_path):
    env = {"PATH": "/usr/bin:/bin", "FER2013_DIR": str(tmp_path), "RUN": str(tmp_path / "no_run"), "NAME": "x",
           "BUNDLE": "fer2013_x", "REF": str(tmp_path / "ref"), "AGAINST": str(tmp_path / "a.json"),
           "OUT": str(tmp_path / "out")}
    r = subprocess.run(["bash", "benchmarks/release_candidate.sh"], cwd=REPO, env=env, capture_output=True, text=True)
    assert r.returncode == 2
    assert "no_run/int8/x.int8.onnx does not exist" in r.stderr and "nox -s distill" in r.stderr
    assert not (tmp_path / "out").exists()


def test_fast_candidate_names_the_missing_run_or_side_bundle_and_writes_nothing(tmp_path):
    env = {"PATH": "/usr/bin:/bin", "FER2013_DIR": str(tmp_path), "RUN": str(tmp_path / "no_run"), "NAME": "x",
           "BUNDLE": "fer2013_x", "AGAINST": str(tmp_path / "a.json"), "OUT": str(tmp_path / "out")}
    r = subprocess.run(["bash", "benchmarks/fast_candidate.sh"], cwd=REPO, env=env, capture_output=True, text=True)
    assert r.returncode == 2
    assert "no_run/int8/x.int8.onnx does not exist" in r.stderr and "nox -s distill" in r.stderr
    run = tmp_path / "run"
    for f in ("int8/x.int8.onnx", "onnx/x.onnx"):
        (run / f).parent.mkdir(parents=True, exist_ok=True)
        (run / f).write_bytes(b"")
    (tmp_path / "a.json").write_text("{}")
    env.update(RUN=str(run), SIDE=str(tmp_path / "no_bundle"))
    r = subprocess.run(["bash", "benchmarks/fast_candidate.sh"], cwd=REPO, env=env, capture_output=True, text=True)
    assert r.returncode == 2 and "no_bundle does not exist" in r.stderr
    assert not (tmp_path / "out").exists()
