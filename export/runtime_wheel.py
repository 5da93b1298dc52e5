"""``nox -s wheel``: the robot runtime as its own distribution, ``ferry-robot``: a pure-Python wheel for Python
>= 3.8 (ROS Noetic) that depends on numpy, ``opencv-python-headless<5`` and onnxruntime only — no torch.

``python -m export.runtime_wheel [--out dist] [--bundle models/release/current | --no-bundle]``

The wheel holds ``ferry_robot/`` (with the vendored YuNet) and, by default, the current release bundle as
``ferry_robot/release/`` so ``EmotionRecognizer()`` and ``ferry-robot --image X`` work on a fresh install. The
bundle is checked with the runtime's own reader before it is packed. The version is ``ferry_robot.__version__``;
the training distribution (``ferry``, Python >= 3.11) is built from the repository's own ``pyproject.toml``.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import ferry_robot
from ferry.config import setup_logging

log = logging.getLogger(__name__)
ROOT = Path(__file__).resolve().parents[1]
DEPENDENCIES = ("numpy>=1.17", "opencv-python-headless>=4.8,<5", "onnxruntime>=1.10")
PYPROJECT = """\
[build-system]
requires = ["setuptools>=61"]
build-backend = "setuptools.build_meta"

[project]
name = "ferry-robot"
version = "{version}"
description = "ferry's robot runtime: multi-face emotion recognition from a release bundle (ONNX), ROS 1 node"
requires-python = ">=3.8"
license = {{text = "MIT"}}
dependencies = {deps}

[project.scripts]
ferry-robot = "ferry_robot.cli:main"

[tool.setuptools]
packages = ["ferry_robot"]

[tool.setuptools.package-data]
ferry_robot = ["models/*", "release/*"]
"""


class WheelError(RuntimeError):
    """The wheel could not be built (names the step and the fix)."""


def build(out_dir: Path, bundle: Path | None = ROOT / "models" / "release" / "current") -> Path:
    """Build ``ferry_robot-<version>-py3-none-any.whl`` into ``out_dir``; returns its path."""
    from ferry_robot.bundle import load_bundle

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="ferry-wheel-") as td:
        stage = Path(td)
        pkg = stage / "ferry_robot"
        shutil.copytree(ROOT / "ferry_robot", pkg, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "release"))
        if bundle is not None:
            b = load_bundle(str(bundle))  # BundleError: never pack a bundle the runtime cannot load
            (pkg / "release").mkdir()
            for name in b.files:
                shutil.copyfile(Path(b.root) / name, pkg / "release" / name)
            log.info("wheel: packing release bundle %s (%s)", b.name, Path(b.root).resolve())
        (stage / "pyproject.toml").write_text(PYPROJECT.format(version=ferry_robot.__version__,
                                                               deps=json.dumps(list(DEPENDENCIES))))
        before = set(out_dir.glob("*.whl"))
        r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out_dir), str(stage)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise WheelError(f"pip wheel failed: {r.stderr.strip()[-2000:]}")
    name = f"ferry_robot-{ferry_robot.__version__}-py3-none-any.whl"
    wheel = out_dir / name
    if not wheel.is_file():
        raise WheelError(f"pip wheel wrote {sorted(p.name for p in set(out_dir.glob('*.whl')) - before)}, "
                         f"not {name}")
    log.info("wheel: %s (%.2f MB)", wheel, wheel.stat().st_size / 1e6)
    return wheel


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ferry-wheel", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="dist", help="folder for the wheel (default: dist)")
    ap.add_argument("--bundle", default=str(ROOT / "models" / "release" / "current"),
                    help="release bundle packed as ferry_robot/release (default: models/release/current)")
    ap.add_argument("--no-bundle", action="store_true", help="pack no bundle (the robot passes --model)")
    args = ap.parse_args(argv)
    setup_logging()
    from ferry_robot.bundle import BundleError

    try:
        wheel = build(Path(args.out), None if args.no_bundle else Path(args.bundle))
    except BundleError as e:
        log.error("wheel: --bundle %s: %s", args.bundle, e)
        return 2
    except WheelError as e:
        log.error("wheel: %s", e)
        return 1
    print(json.dumps({"wheel": str(wheel), "bytes": wheel.stat().st_size}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
