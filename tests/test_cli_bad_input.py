"""Every stage CLI, run as a user runs it (``python -m MODULE``), answers bad input with one line and exit 1 or 2,
never a traceback and never a hang (issue 22, class 5). Each row is a real bad input, made in a temporary folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _world(tmp: Path) -> dict[str, str]:
    (tmp / "a-file").write_text("not a folder\n")
    (tmp / "empty-folder").mkdir()
    (tmp / "notjson.json").write_text("{artifacts: [")
    (tmp / "empty.json").write_text("{}")
    (tmp / "list.json").write_text(json.dumps({"artifacts": {"x": 1}, "profile": {"name": "p"}}))
    os.mkfifo(tmp / "fifo.json")
    os.mkfifo(tmp / "fifo.mp4")
    (tmp / "teacher-missing.toml").write_text(f'out_dir = "{tmp}/run"\n'
                                              f'teacher_checkpoint = "{tmp}/no-teacher.safetensors"\n')
    (tmp / "out-is-file.toml").write_text(f'out_dir = "{tmp}/a-file"\nteacher_checkpoint = ""\n')
    (tmp / "profile-typo.toml").write_text("[budget]\nfaces = 3\n")
    return {"tmp": str(tmp)}


CASES = [  # (id, module, argv, exit code, fragment of the one error line)
    ("audit: data missing", "ferry.audit", ["--data", "{tmp}/nope"], 2, "does not exist"),
    ("audit: --out is a file", "ferry.audit", ["--data", "{tmp}/empty-folder", "--out", "{tmp}/a-file"], 2,
     "is a file"),
    ("teacher: --out is a file", "optimize.teacher", ["--out", "{tmp}/a-file"], 2, "is a file"),
    ("distill: no teacher", "optimize.distill", ["--teacher", "{tmp}/nope.safetensors"], 2, "no artifact record"),
    ("prune: no src", "optimize.prune", ["--src", "{tmp}/nope.safetensors"], 2, "no artifact record"),
    ("export: opset 99", "export.onnx_export", ["--src", "{tmp}/nope.safetensors", "--set", "opset=99"], 2,
     "opset"),
    ("quantize: calib_n 0", "export.quantize", ["--src", "{tmp}/nope.onnx", "--set", "calib_n=0"], 2, "calib_n"),
    ("release: report missing", "export.release", ["--report", "{tmp}/nope.json"], 2, "does not exist"),
    ("release: report not JSON", "export.release", ["--report", "{tmp}/notjson.json"], 2, "not JSON"),
    ("release: report empty object", "export.release", ["--report", "{tmp}/empty.json"], 2,
     "not a profile report"),
    ("release: artifacts not a list", "export.release", ["--report", "{tmp}/list.json"], 2, "not a profile report"),
    ("release: report a FIFO", "export.release", ["--report", "{tmp}/fifo.json"], 2, "not a regular file"),
    ("ship: status of a mistyped DEST", "export.ship", ["--to", "{tmp}/nope", "--status"], 2,
     "nothing was shipped there"),
    ("ship: bundle missing", "export.ship", ["--to", "{tmp}/robot", "--bundle", "{tmp}/nope", "--create"], 2,
     "invalid bundle"),
    ("evaluate: model missing", "profiles.evaluate", ["{tmp}/nope.onnx", "--data", "{tmp}/empty-folder"], 2, "nope"),
    ("evaluate: threads 100000", "profiles.evaluate", ["{tmp}/nope.onnx", "--threads", "100000"], 2, "threads"),
    ("profile: no such profile", "profiles.run", ["--profile", "{tmp}/nope.toml"], 2, "nope.toml"),
    ("profile: unknown key", "profiles.run", ["--profile", "{tmp}/profile-typo.toml"], 2, "budget"),
    ("report: profile.json missing", "profiles.report", ["{tmp}/nope.json"], 2, "nope.json"),
    ("pipeline: teacher checkpoint missing", "pipeline.run", ["--recipe", "{tmp}/teacher-missing.toml"], 2,
     "train_teacher_if_missing"),
    ("pipeline: out_dir is a file", "pipeline.run", ["--recipe", "{tmp}/out-is-file.toml"], 2, "is a file"),
    ("wheel: bundle missing", "export.runtime_wheel", ["--bundle", "{tmp}/nope", "--out", "{tmp}/dist"], 2, "nope"),
    ("robot: image missing", "ferry_robot.cli", ["--image", "{tmp}/nope.jpg"], 2, "nope.jpg"),
    ("robot: video is a FIFO", "ferry_robot.cli", ["--video", "{tmp}/fifo.mp4"], 2, "fifo.mp4"),
]


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, str]:
    return _world(tmp_path_factory.mktemp("bad"))


@pytest.mark.parametrize("module, argv, code, fragment", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_stage_cli_bad_input_is_one_line_no_traceback(world, module, argv, code, fragment):
    args = [a.format(**world) for a in argv]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("FER2013_DIR", None)
    proc = subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, capture_output=True, text=True,
                          timeout=120, env=env, stdin=subprocess.DEVNULL)
    err = proc.stderr
    assert "Traceback" not in err, err[-3000:]
    assert proc.returncode == code, (proc.returncode, err[-2000:])
    errors = [ln for ln in err.splitlines() if " ERROR " in ln or ln.startswith(("ERROR", "error", "ferry"))
              or ": error:" in ln]
    assert errors and any(fragment in ln for ln in errors), err[-2000:]
