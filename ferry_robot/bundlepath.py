"""Where release bundles are, and which names may stand inside one: the ground floor of the runtime's bundle code
(``bundle`` and ``selftest`` read names with it; the CLI, the API and the ROS node find the default bundle with it).
Python 3.8 compatible, stdlib only.
"""

from __future__ import annotations

import os
from typing import Any, Optional

DEFAULT_BUNDLE = os.path.join("models", "release", "current")
_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the source checkout, when run from one
PACKAGED_BUNDLE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "release")  # in the ferry-robot wheel


class NoBundle(ValueError):
    """No bundle was named and none is at the default places; the message lists where it looked and the fix."""


def default_bundle() -> str:
    """$FERRY_BUNDLE, else models/release/current relative to the working directory, else to the source checkout,
    else the release bundle packed into the installed ``ferry-robot`` wheel."""
    env = os.environ.get("FERRY_BUNDLE")
    if env:
        return env
    for base in (os.getcwd(), _REPO):
        p = os.path.join(base, DEFAULT_BUNDLE)
        if os.path.isdir(p):
            return p
    if os.path.isfile(os.path.join(PACKAGED_BUNDLE, "manifest.json")):
        return PACKAGED_BUNDLE
    raise NoBundle("no --model given and no release bundle at {} (looked in {} and {}, and in the installed "
                   "wheel); pass --model BUNDLE_DIR (a folder with model.onnx + manifest.json), set FERRY_BUNDLE, "
                   "or commit a release bundle at {}".format(DEFAULT_BUNDLE, os.getcwd(), _REPO, DEFAULT_BUNDLE))


def bare_name_problem(name: Any, what: str) -> Optional[str]:
    """Why ``name`` is not a bare file name inside the bundle folder, or None."""
    if not isinstance(name, str) or not name:
        return "{} must be a file name (a non-empty string), got {!r}".format(what, name)
    if (name in (".", "..") or "/" in name or "\\" in name or os.path.isabs(name) or "\0" in name
            or os.path.basename(name) != name):
        return ("{} is {!r}: it must be a bare file name inside the bundle folder (no folders, no '..', not "
                "absolute), e.g. 'model.onnx'".format(what, name))
    return None
