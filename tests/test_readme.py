"""The README cannot drift from the CLIs: every command it shows — in a code block or an inline code span — names a
nox session that exists, and every ``--flag`` it passes is one the command's own ``--help`` lists."""

from __future__ import annotations

import ast
import functools
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()


def _sessions() -> dict[str, str | None]:
    """nox session name -> the module its ``_stage(session, "module")`` runs (None for other sessions)."""
    tree = ast.parse((REPO / "noxfile.py").read_text())
    out: dict[str, str | None] = {}
    for fn in tree.body:
        if isinstance(fn, ast.FunctionDef) and any("session" in ast.unparse(d) for d in fn.decorator_list):
            mod = None
            for node in ast.walk(fn):
                if isinstance(node, ast.Call) and ast.unparse(node.func) == "_stage" and len(node.args) > 1:
                    mod = ast.literal_eval(node.args[1])
            out[fn.name] = mod
    return out


def _commands() -> list[str]:
    """Every command line the README shows (code blocks, with line continuations joined, and inline spans)."""
    cmds = []
    blocks = re.findall(r"^```([A-Za-z]*)\n(.*?)^```", README, re.S | re.M)  # fences at a line start, in pairs
    for block in (text for lang, text in blocks if lang in ("", "bash", "sh")):
        for line in block.replace("\\\n", " ").splitlines():
            for part in re.split(r"&&|\|\|?|;", line.split("#")[0]):
                part = part.strip().strip("()")
                if re.match(r"(nox -s|ferry-robot|python3? -m ferry_robot)", part):
                    cmds.append(part)
    cmds += re.findall(r"`((?:nox -s|ferry-robot) [^`]*)`", README)
    return sorted(set(cmds))


def _flags(cmd: str) -> list[str]:
    words = shlex.split(cmd.replace("[", " ").replace("]", " ").replace("|", " "))
    return sorted({w.split("=")[0] for w in words if w.startswith("--") and len(w) > 2})


@functools.lru_cache(maxsize=None)
def _help(module: str) -> str:
    r = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, cwd=REPO,
                       timeout=600)
    assert r.returncode == 0, f"python -m {module} --help failed: {r.stderr[-2000:]}"
    return r.stdout


CMDS = _commands()
SESSIONS = _sessions()


def test_the_readme_shows_commands() -> None:
    assert len(CMDS) >= 10 and any(c.startswith("nox -s distill") for c in CMDS)


@pytest.mark.parametrize("cmd", CMDS)
def test_readme_command_matches_its_cli(cmd: str) -> None:
    if cmd.startswith("nox -s"):
        name = cmd.split()[2]
        assert name in SESSIONS, f"README runs `nox -s {name}`, which the noxfile does not define ({sorted(SESSIONS)})"
        args = cmd.split(" -- ", 1)[1] if " -- " in cmd else ""
        module = SESSIONS[name]
        if module is None:  # tests, robot38: posargs go to pytest
            return
    else:
        args, module = cmd, "ferry_robot.cli"
        if "ferry_robot.ros_node" in cmd:
            return  # rospy's _param:=value arguments, no --flags
    text = _help(module)
    missing = [f for f in _flags(args) if f not in text]
    assert not missing, f"README: `{cmd}` passes {missing}, which `python -m {module} --help` does not list"
