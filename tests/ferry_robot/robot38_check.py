"""The robot runtime on the robot's Python (3.8, ROS Noetic) with only numpy, opencv and onnxruntime.

1. Byte-compiles every module of ferry_robot/ with this interpreter (catches 3.9+ syntax).
2. Imports each of them (catches 3.9+ stdlib APIs and runtime annotations evaluated at import, and any import of
   torch, onnx or ferry/ training code), and checks that none pulled in torch/onnx/tqdm; reports whether this
   OpenCV has ``cv2.FaceDetectorYN`` (YuNet, the default detector) and loads the vendored model with it.
   With FERRY_ROBOT_INSTALLED=1 (``nox -s robot38``) it checks the installed ``ferry-robot`` wheel, not the
   checkout: the checkout is kept off ``sys.path`` and the ROS node's subprocess.
3. Runs the runtime tests (tests/ferry_robot/test_*.py) without conftest.py (the training suite's). The ROS tests run
   too when rospy imports (Debian's rospy is pure Python: the nox session adds it with a debian-ros.pth) and skip
   with the reason otherwise; the training-parity test skips (no torch here).

    python tests/ferry_robot/robot38_check.py [extra pytest args]     # nox -s robot38
"""

from __future__ import annotations

import importlib
import os
import sys
from typing import List, Optional

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
FORBIDDEN = ("torch", "onnx", "tqdm", "timm", "ferry", "optimize", "export", "profiles", "models")


def main(argv: Optional[List[str]] = None) -> int:
    installed = os.environ.get("FERRY_ROBOT_INSTALLED") == "1"  # nox -s robot38: the ferry-robot wheel
    if not installed:
        sys.path.insert(0, REPO)
    import ferry_robot

    pkg = os.path.dirname(os.path.abspath(ferry_robot.__file__))
    if installed and os.path.abspath(pkg) == os.path.join(REPO, "ferry_robot"):
        print("robot38: ferry_robot was imported from the checkout ({}), not the installed wheel".format(pkg),
              file=sys.stderr)
        return 1
    print("robot38: ferry_robot {} from {}".format(ferry_robot.__version__, pkg))
    mods = sorted(f[:-3] for f in os.listdir(pkg) if f.endswith(".py"))
    for m in mods:
        src = os.path.join(pkg, m + ".py")
        with open(src) as f:
            compile(f.read(), src, "exec", dont_inherit=True)  # SyntaxError on 3.9+ syntax
    for m in mods:
        importlib.import_module("ferry_robot" if m == "__init__" else "ferry_robot." + m)
    leaked = sorted(name for name in sys.modules if name.split(".")[0] in FORBIDDEN)
    if leaked:
        print("robot38: the runtime imported {}".format(", ".join(leaked)), file=sys.stderr)
        return 1
    print("robot38: Python {}: {} modules compile and import without torch/onnx".format(
        sys.version.split()[0], len(mods)))
    import cv2
    from ferry_robot.detect import YuNetDetector, yunet_support

    reason = yunet_support()
    if reason is None:
        YuNetDetector()  # the vendored file loads and matches its pinned sha256
        print("robot38: OpenCV {} has cv2.FaceDetectorYN: the vendored YuNet loads (default detector)".format(
            cv2.__version__))
    else:
        print("robot38: {}: the runtime falls back to the Haar cascade".format(reason))
    import pytest

    tests = sorted(os.path.join(HERE, f) for f in os.listdir(HERE) if f.startswith("test_") and f.endswith(".py"))
    return int(pytest.main(["--noconftest", "-p", "no:cacheprovider",  # every runtime test, ROS ones included
                            "--rootdir", REPO, "-c", os.path.join(REPO, "pyproject.toml")] + tests +
                           list(sys.argv[1:] if argv is None else argv)))


if __name__ == "__main__":
    sys.exit(main())
