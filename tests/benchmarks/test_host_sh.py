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


def test_both_release_chains_bundle_at_the_crop_policy_the_validation_faces_chose(tmp_path):
    """chain.sh's bundle_at_chosen_crop: bundle, robot-crop benchmark, then the bundle rewritten at the policy read
    from that benchmark's JSON — the steps release_candidate.sh and fast_candidate.sh share (run with a stub $PY)."""
    log = tmp_path / "calls.txt"
    stub = tmp_path / "py"
    stub.write_text('#!/bin/bash\necho "$*" >> "$LOG"\n[ "$1" = -c ] && echo "-0.05 0.1"\nexit 0\n')
    stub.chmod(0o755)
    for name in ("release_candidate.sh", "fast_candidate.sh"):
        assert "source benchmarks/chain.sh" in (REPO / "benchmarks" / name).read_text(), name
        assert "bundle_at_chosen_crop " in (REPO / "benchmarks" / name).read_text(), name
    subprocess.run(["bash", "-c", f'source {REPO}/benchmarks/chain.sh && '
                    'bundle_at_chosen_crop rep.json "m.int8@none" out/B t 1000 a.json'], cwd=tmp_path, check=True,
                   env={"PATH": "/usr/bin:/bin", "PY": str(stub), "LOG": str(log)})
    calls = log.read_text().splitlines()
    assert calls[0] == "-m export.release --report rep.json --artifact m.int8@none --out out/B"
    assert calls[1].startswith("benchmarks/bench_robot.py --model out/B ") and "--per-class 1000" in calls[1]
    assert "--against a.json" in calls[1] and "--json-out docs/bench/robot_t.json" in calls[1]
    assert calls[2].startswith("-c ") and calls[2].endswith("docs/bench/robot_t.json")
    assert calls[3] == ("-m export.release --report rep.json --artifact m.int8@none --out out/B "
                        "--crop-margin -0.05 --crop-shift 0.1")
