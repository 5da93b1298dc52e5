"""``nox -s ship -- --to DEST``: install a release bundle on a robot, atomically, keeping earlier releases.

``python -m export.ship --to DEST [--bundle models/release/current] [--create] [--rollback] [--status]
[--ssh-config FILE] [--bwlimit KBITS] [--remote-python CMD] [--runtime dist/ferry_robot-V-py3-none-any.whl]``

``--runtime WHEEL`` brings the runtime along: the wheel is uploaded, checked by sha256 and installed with the
robot's Python into ``DEST/runtime/lib`` (``pip install --target``, no dependencies: numpy, opencv and onnxruntime
are that Python's own), kept only if it imports there; the new bundle is then checked with it. The robot runs it as
``PYTHONPATH=DEST/runtime/lib python3 -m ferry_robot.ros_node`` (or ``roslaunch ferry_ros emotions.launch``
with ``python:="env PYTHONPATH=DEST/runtime/lib python3"``). A bundle checked with a newer runtime than the robot
has is refused by the robot's reader, with the upgrade command.

DEST is a local folder or ``[user@]host:path`` (OpenSSH's ``ssh``/``scp``; host keys are checked as your ssh
config says — this tool never turns that off; it adds ``BatchMode=yes`` so it never prompts). A DEST that does not
exist yet is created only with ``--create`` (a mistyped path is an error, not a new folder). Layout at DEST::

    releases/<name>-<model sha256[:12]>-<manifest sha256[:8]>/{model.onnx, [detector,] manifest.json, SHA256SUMS}
    current  -> releases/<id>     (what the robot loads)
    previous -> releases/<id>     (what --rollback returns to)
    .staging/<id>.<token>/        (uploads in progress)

A ship: (1) verify the bundle here (``ferry_robot.bundle.load_bundle``); (2) upload every file it names
(``Bundle.files``) to a fresh staging folder; (3) on the receiving side, ``sha256sum -c`` the staged files against
the sums computed here, then load them with the robot's own reader (``ferry_robot.bundle.load_bundle``, run by the
robot's Python: ``--remote-python``, default ``python3``; this Python for a local DEST); (4) rename the staging
folder into ``releases/``; (5) point ``previous`` at the old release and flip ``current`` with ``rename(2)`` of a
new symlink over it. Until step 5 the robot's ``current`` is untouched, so a ship killed or failing anywhere leaves
the robot on its previous release; a failed upload removes its staging folder, and a killed one's is removed by the
next ship. ``--rollback`` makes ``previous`` current again only after the same two checks on it (its checksums
and the robot's reader), so a corrupted previous release is refused and ``current`` stays as it is. Both sides run
the same POSIX sh script (GNU coreutils: ``sha256sum``, ``mv -T``).

Exit status: 0 done (the new state is printed as JSON), 1 the ship or rollback failed and ``current`` is unchanged,
2 bad input (the bundle, DEST or an option; nothing was touched).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import logging
import os
import re
import secrets
import shlex
import shutil
import threading
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import ferry_robot
from ferry.config import setup_logging
from ferry.io import sha256_file
from ferry_robot.bundle import MANIFEST, BundleError, load_bundle

log = logging.getLogger(__name__)
SUMS = "SHA256SUMS"
DEFAULT_BUNDLE = "models/release/current"

# One script for both sides: ``sh -c SCRIPT ferry-ship CMD ROOT ...`` here, ``ssh HOST sh -s -- CMD ROOT ...`` there.
# ``commit`` and ``rollback`` end with the robot's Python command (its words as separate arguments), which runs the
# runtime's own bundle reader on the release before ``current`` may point at it.
REMOTE_SH = r"""
set -eu
cmd=$1; root=$2
die() { echo "ferry-ship: $*" >&2; exit 3; }
bad() { echo "ferry-ship: $*" >&2; exit 4; }  # bad input: nothing was touched
READER='
import sys
try:
    from ferry_robot.bundle import BundleError, load_bundle
except ImportError as e:
    sys.exit("ferry_robot is not importable by this Python (%s): install it, or pass --remote-python" % e)
try:
    load_bundle(sys.argv[1])
except BundleError as e:
    sys.exit(str(e))
'
verify() {  # verify DIR: DIR's files match its SHA256SUMS (else $why says which do not)
    [ -f "$1/SHA256SUMS" ] || { why="it has no SHA256SUMS"; return 1; }
    why=$(cd "$1" && sha256sum -c --strict --quiet SHA256SUMS 2>&1) && return 0
    why=$(printf '%s' "$why" | tr '\n' ' '); return 1
}
rtpath() {  # the shipped runtime (ship --runtime) comes first on the reader's path when there is one
    if [ -d "$PWD/runtime/lib" ]; then echo "$PWD/runtime/lib${PYTHONPATH:+:$PYTHONPATH}"; else echo "${PYTHONPATH:-}"; fi
}
loads() {  # loads DIR PYTHON...: the robot's reader accepts DIR (else $why says why)
    d=$1; shift
    [ $# -gt 0 ] || die "no Python command given for the robot's bundle reader"
    why=$(PYTHONPATH=$(rtpath) "$@" -c "$READER" "$d" 2>&1) && return 0
    why="$*: $(printf '%s' "$why" | tr '\n' ' ')"; return 1
}
flip() {  # flip current to releases/$1, previous to the old current (previous first: a kill between is harmless)
    new="releases/$1"
    old=$(readlink current 2>/dev/null || true)
    if [ -n "$old" ] && [ "$old" != "$new" ]; then
        ln -sfn "$old" .previous.new && mv -Tf .previous.new previous
    fi
    ln -sfn "$new" .current.new && mv -Tf .current.new current
}
if [ "$cmd" = hold ]; then  # hold ROOT CREATE(0|1) WAIT_S
    if [ ! -d "$root" ]; then
        [ -e "$root" ] && bad "$root exists and is not a folder"
        [ "$3" = x ] && die "$root does not exist (nothing shipped there yet)"
        [ "$3" = 1 ] || bad "$root does not exist; check the path, or pass --create to make it"
        mkdir -p "$root"
        echo "created=$root"
    fi
    mkdir -p "$root/releases" "$root/.staging"
fi
if ! cd "$root" 2>/dev/null; then
    [ "$cmd" = status ] && bad "$root does not exist (nothing was shipped there; check the path)"
    die "$root does not exist (nothing shipped there yet)"
fi
case "$cmd" in
hold)  # hold ROOT CREATE(0|1) WAIT_S: one ship at a time changes a DEST. This shell holds DEST/.ship.lock (flock)
    # until the ship closes its stdin (or dies: the lock goes with this shell), and meanwhile every other command
    # of that ship runs; so the staging folders left here are those of killed ships, and are removed.
    if command -v flock >/dev/null 2>&1; then
        exec 9>>.ship.lock
        flock -w "$4" 9 || die "another ship at $root holds its lock (waited $4 s); try again when it is done"
    fi
    for d in .staging/* .staging/.[!.]*; do [ -e "$d" ] && rm -rf -- "$d"; done  # stale uploads of killed ships
    echo locked=1
    cat >/dev/null 9>&-
    exit 0
    ;;
prepare)
    mkdir -- ".staging/$3"
    ;;
discard)  # discard ROOT STAGING_NAME (after a failed upload)
    rm -rf -- ".staging/$3"
    exit 0
    ;;
commit)  # commit ROOT ID STAGING_NAME PYTHON...
    id=$3; st=".staging/$4"; shift 4
    [ -d "$st" ] || die "staging folder $root/$st is missing"
    verify "$st" || { rm -rf -- "$st"; die "checksum mismatch in $root/$st ($why); staged files discarded, current release unchanged"; }
    loads "$st" "$@" || { rm -rf -- "$st"; die "the robot's bundle reader refuses the staged release ($why); staged files discarded, current release unchanged"; }
    if [ -d "releases/$id" ]; then
        verify "releases/$id" || die "releases/$id exists but fails its checksums ($why); remove it by hand, current release unchanged"
        rm -rf -- "$st"
    else
        mv -T -- "$st" "releases/$id"
    fi
    flip "$id"
    ;;
runtime)  # runtime ROOT STAGING_NAME WHEEL SHA256 PYTHON...: install the wheel into ROOT/runtime/lib
    st=".staging/$3"; whl=$4; sha=$5; shift 5
    [ -f "$st/$whl" ] || die "staged wheel $root/$st/$whl is missing"
    got=$(sha256sum "$st/$whl" | cut -d' ' -f1)
    [ "$got" = "$sha" ] || { rm -rf -- "$st"; die "checksum mismatch for the staged wheel $whl; runtime unchanged"; }
    mkdir -p runtime; rm -rf runtime/.lib.new runtime/.lib.old
    why=$("$@" -m pip install --quiet --no-deps --no-compile --disable-pip-version-check --target runtime/.lib.new \
          "$st/$whl" 2>&1) || { rm -rf runtime/.lib.new "$st"; die "pip could not install $whl with $* ($(printf '%s' "$why" | tr '\n' ' ')); runtime unchanged"; }
    ver=$(PYTHONPATH="$PWD/runtime/.lib.new" "$@" -c "import ferry_robot.pipeline, ferry_robot.ros_node, ferry_robot; print(ferry_robot.__version__)" 2>&1) || {
        rm -rf runtime/.lib.new "$st"
        die "the shipped runtime does not import with $* ($(printf '%s' "$ver" | tr '\n' ' ')): install numpy, opencv-python-headless<5 and onnxruntime for that Python; runtime unchanged"; }
    [ -d runtime/lib ] && mv -T runtime/lib runtime/.lib.old
    mv -T runtime/.lib.new runtime/lib; rm -rf runtime/.lib.old "$st"
    printf 'runtime=%s\n' "$ver"
    exit 0
    ;;
rollback)  # rollback ROOT PYTHON...
    shift 2
    prev=$(readlink previous 2>/dev/null) || die "no previous release at $root (nothing to roll back to)"
    [ -d "$prev" ] || die "previous release $root/$prev is missing; current release unchanged"
    verify "$prev" || die "previous release $root/$prev fails its checksums ($why); refusing to roll back to it, current release unchanged (ship a good bundle instead)"
    loads "$prev" "$@" || die "previous release $root/$prev does not load with the robot's bundle reader ($why); refusing to roll back to it, current release unchanged"
    cur=$(readlink current 2>/dev/null || true)
    ln -sfn "$prev" .current.new && mv -Tf .current.new current
    if [ -n "$cur" ]; then ln -sfn "$cur" .previous.new && mv -Tf .previous.new previous; fi
    ;;
status)
    ;;
*) die "unknown command $cmd" ;;
esac
if [ -f runtime/lib/ferry_robot/__init__.py ]; then
    printf 'runtime=%s\n' "$(sed -n 's/^__version__ = "\(.*\)"/\1/p' runtime/lib/ferry_robot/__init__.py)"
fi
printf 'current=%s\n' "$(readlink current 2>/dev/null || true)"
printf 'previous=%s\n' "$(readlink previous 2>/dev/null || true)"
for r in releases/*; do [ -d "$r" ] && printf 'release=%s\n' "${r#releases/}"; done
exit 0
"""


class ShipError(RuntimeError):
    """A ship or rollback failed; the robot's ``current`` release is unchanged unless the message says otherwise."""


class ShipInputError(ShipError):
    """The bundle, the destination or an option is wrong; nothing was touched (exit status 2)."""


@dataclass(frozen=True)
class Target:
    host: str | None  # [user@]host for ssh, None for a local folder
    path: str

    @classmethod
    def parse(cls, dest: str) -> "Target":
        """scp's rule: ``[user@]host:path`` when a colon comes before any slash; otherwise a local path."""
        if not dest.strip():
            raise ShipInputError("--to is empty: give a local folder or [user@]host:path")
        m = re.match(r"^([^/:]+):(.*)$", dest)
        if m and not Path(dest).exists():
            host, path = m.groups()
            if host.startswith("-"):
                raise ShipInputError(f"--to {dest!r}: host {host!r} starts with '-', which ssh would read as an "
                                     f"option; refusing it (give [user@]host:path)")
            if re.search(r"\s", host):
                raise ShipInputError(f"--to {dest!r}: host {host!r} contains white space")
            if not path:
                raise ShipInputError(f"--to {dest!r}: give a folder after the colon, e.g. {host}:ferry")
            return cls(host, "./" + path if path.startswith("-") else path)
        return cls(None, str(Path(dest).resolve()))

    def __str__(self) -> str:
        return f"{self.host}:{self.path}" if self.host else self.path


@dataclass(frozen=True)
class ShipConfig:
    ssh_config: str | None = None  # ssh -F FILE (Host, Port, IdentityFile, UserKnownHostsFile ...)
    bwlimit_kbits: int | None = None  # scp -l (Kbit/s), for a robot on Wi-Fi
    connect_timeout_s: int = 10
    timeout_s: float = 600.0
    lock_wait_s: float = 60.0  # how long a ship waits for another ship to the same DEST to finish
    remote_python: str = "python3"  # the robot's Python with ferry_robot (a command line, e.g. "env PYTHONPATH=...
    #                                 python3"); runs the runtime's bundle reader there. A local DEST uses this Python.

    def __post_init__(self) -> None:
        if self.bwlimit_kbits is not None and self.bwlimit_kbits <= 0:
            raise ShipInputError(f"--bwlimit must be > 0 Kbit/s, got {self.bwlimit_kbits}")
        if self.ssh_config is not None and not Path(self.ssh_config).is_file():
            raise ShipInputError(f"--ssh-config {self.ssh_config}: no such file")
        try:
            words = shlex.split(self.remote_python)
        except ValueError as e:
            raise ShipInputError(f"--remote-python {self.remote_python!r}: {e}") from None
        if not words:
            raise ShipInputError("--remote-python is empty: give the robot's Python command, e.g. python3")

    def ssh_opts(self) -> list[str]:
        opts = ["-o", "BatchMode=yes", "-o", f"ConnectTimeout={self.connect_timeout_s}",
                "-o", "ServerAliveInterval=5", "-o", "ServerAliveCountMax=3"]
        return (["-F", self.ssh_config] if self.ssh_config else []) + opts


def _reader(target: Target, cfg: ShipConfig) -> list[str]:
    """The Python command that runs the robot's bundle reader on the receiving side."""
    return shlex.split(cfg.remote_python) if target.host else [sys.executable]


def _run(cmd: list[str], cfg: ShipConfig, what: str, **kw: Any) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=cfg.timeout_s, **kw)
    except FileNotFoundError:
        raise ShipError(f"{cmd[0]} is not installed here (apt-get install openssh-client coreutils)") from None
    except subprocess.TimeoutExpired:
        raise ShipError(f"{what} ran past {cfg.timeout_s:.0f} s and was stopped; check the link to the robot, "
                        f"then `--status` to see which release is current") from None


def _one_line(stderr: str) -> str:
    """Our script's own messages when it gave any (ssh's banner noise dropped), else all of stderr on one line."""
    lines = [ln.strip() for ln in stderr.strip().splitlines() if ln.strip()]
    ours = [ln[len("ferry-ship: "):] for ln in lines if ln.startswith("ferry-ship: ")]
    return "; ".join(ours or lines) or "no message"


def _local_env() -> dict[str, str]:
    """The environment of the receiver script for a local DEST: this Python reads with this checkout's runtime."""
    here = str(Path(ferry_robot.__file__).resolve().parents[1])
    return {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p)}


def _receiver(target: Target, cfg: ShipConfig, args: list[str]) -> tuple[list[str], dict[str, str] | None]:
    """The command (and its environment) that runs the receiver script with ``args`` at ``target``: ``sh`` here for
    a local DEST, over ssh for ``host:path``."""
    if target.host is None:
        return ["sh", "-c", REMOTE_SH, "ferry-ship", *args], _local_env()
    remote = "sh -c " + shlex.quote(REMOTE_SH) + " ferry-ship " + " ".join(shlex.quote(a) for a in args)
    return ["ssh", *cfg.ssh_opts(), "--", target.host, remote], None


def _remote(target: Target, cfg: ShipConfig, *args: str) -> dict[str, Any]:
    cmd, env = _receiver(target, cfg, list(args))
    proc = _run(cmd, cfg, f"{args[0]} at {target}", env=env)
    if proc.returncode == 4:
        raise ShipInputError(_one_line(proc.stderr))  # names the folder and the fix
    if proc.returncode != 0:
        code = "" if proc.returncode == 3 else f" (exit {proc.returncode})"
        raise ShipError(f"{target}: {args[0]} failed{code}: {_one_line(proc.stderr)}")
    state: dict[str, Any] = {"releases": []}
    for line in proc.stdout.splitlines():
        k, _, v = line.partition("=")
        if k == "release":
            state["releases"].append(v)
        elif k in ("current", "previous"):
            state[k] = v or None
        elif k == "created":
            state["created"] = True
        elif k == "runtime":
            state["runtime"] = v
    return state


@contextlib.contextmanager
def _holding(target: Target, cfg: ShipConfig, create: bool | None) -> Iterator[dict[str, Any]]:
    """Hold ``target``'s ship lock for the block: one ship (or rollback) at a time changes a DEST, so two never
    delete each other's staging nor interleave their flips. A process on the target holds the lock until the
    block ends and closes its stdin; if this ship dies, that process (and so the lock) goes with it. ``create``:
    make a missing DEST (True), refuse it as bad input (False), or as "nothing shipped there" (None)."""
    args = ["hold", target.path, {True: "1", False: "0", None: "x"}[create], str(int(cfg.lock_wait_s))]
    cmd, env = _receiver(target, cfg, args)
    try:
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, env=env)
    except FileNotFoundError:
        raise ShipError(f"{cmd[0]} is not installed here (apt-get install openssh-client coreutils)") from None
    state: dict[str, Any] = {}
    line = ""
    try:
        timer = threading.Timer(cfg.lock_wait_s + cfg.timeout_s, proc.kill)
        timer.start()
        try:
            for line in proc.stdout:  # type: ignore[union-attr]
                if line.strip() == "created=" + target.path:
                    state["created"] = True
                if line.strip() == "locked=1":
                    break
        finally:
            timer.cancel()
        if proc.poll() is not None or not line.strip() == "locked=1":
            proc.wait()
            err = _one_line(proc.stderr.read())  # type: ignore[union-attr]
            if proc.returncode == 4:
                raise ShipInputError(err)
            raise ShipError(f"{target}: could not take its ship lock: {err}")
        yield state
    finally:
        if proc.poll() is None:
            try:
                proc.stdin.close()  # type: ignore[union-attr]
                proc.wait(timeout=cfg.timeout_s)
            except (OSError, subprocess.TimeoutExpired):
                proc.kill()
                proc.wait()
        for f in (proc.stdout, proc.stderr):
            if f is not None:
                f.close()


def _upload(target: Target, cfg: ShipConfig, files: list[Path], staging: str) -> None:
    """Copy ``files`` into ``ROOT/.staging/<staging>/`` on the target; a failed copy removes that folder."""
    if target.host is None:
        dst = Path(target.path) / ".staging" / staging
        f = None
        try:
            for f in files:
                shutil.copyfile(f, dst / f.name)
        except OSError as e:
            shutil.rmtree(dst, ignore_errors=True)
            # name the side that failed: a full or read-only robot disk is the destination's problem, not the bundle's
            side = (f"reading {e.filename}" if f is not None and e.filename and Path(e.filename) == Path(f)
                    and e.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EROFS) else f"writing {dst / f.name}"
                    if f is not None else f"into {dst}")
            raise ShipError(f"{target}: upload failed {side} ({e.strerror or e}); staged files removed, "
                            f"the current release is unchanged") from None
        return
    cmd = ["scp", "-q", *cfg.ssh_opts(), *(["-l", str(cfg.bwlimit_kbits)] if cfg.bwlimit_kbits else []), "--",
           *[str(f) for f in files], f"{target.host}:{target.path.rstrip('/')}/.staging/{staging}/"]
    proc = _run(cmd, cfg, f"upload to {target}")
    if proc.returncode != 0:
        try:
            _remote(target, cfg, "discard", target.path, staging)
        except ShipError:
            pass  # the link is down: the next ship removes the stale folder
        raise ShipError(f"{target}: upload failed (exit {proc.returncode}): {_one_line(proc.stderr)}; "
                        f"the current release is unchanged")


def _files(b: Any) -> list[str]:
    """The bundle's files (bare names, as the runtime's reader checked them), none of them the release's own."""
    names = list(b.files)
    if SUMS in names:
        raise ShipInputError(f"{b.root}: the manifest names a file {SUMS!r}, which collides with the release's own "
                             f"checksum file; rewrite the bundle with export.release")
    return names


def install_runtime(target: Target, wheel: Path, cfg: ShipConfig, create: bool = False) -> str:
    """Install (or upgrade) the ``ferry-robot`` wheel at ``target``'s ``runtime/lib`` with the robot's Python
    (``pip --target``, no dependencies: numpy, opencv and onnxruntime are the robot Python's own); the old runtime
    stays until the new one imports there. Returns the installed version."""
    wheel = Path(wheel)
    if not (wheel.is_file() and wheel.name.startswith("ferry_robot-") and wheel.suffix == ".whl"):
        raise ShipInputError(f"--runtime {wheel}: not a ferry_robot-*.whl file; build it with `nox -s wheel`")
    staging = f"runtime.{secrets.token_hex(4)}"
    with _holding(target, cfg, create):
        _remote(target, cfg, "prepare", target.path, staging)
        _upload(target, cfg, [wheel], staging)
        state = _remote(target, cfg, "runtime", target.path, staging, wheel.name, sha256_file(wheel),
                        *_reader(target, cfg))
    log.info("ship: runtime %s installed at %s/runtime/lib", state.get("runtime"), target)
    return str(state.get("runtime"))


def ship(bundle_dir: str | Path, dest: str, cfg: ShipConfig = ShipConfig(), *, create: bool = False,
         runtime: str | Path | None = None) -> dict[str, Any]:
    """Install the bundle at ``dest`` and make it current; returns the target's state after the flip.

    ``create``: make ``dest`` when it does not exist (otherwise that is a :class:`ShipInputError`). ``runtime``: a
    ``ferry_robot-*.whl`` installed first at ``dest/runtime/lib``; the receiver then checks the bundle with it."""
    target = Target.parse(dest)
    if runtime is not None:
        install_runtime(target, Path(runtime), cfg, create)
        create = False
    try:
        b = load_bundle(str(bundle_dir))  # size + sha256 of model.onnx against the manifest
    except BundleError as e:
        raise ShipInputError(f"refusing to ship an invalid bundle: {e}") from None
    root = Path(b.root)
    files = [root / n for n in _files(b)]  # model, detector (+ licence), manifest
    sums = {f.name: sha256_file(f) for f in files}
    model_name = b.manifest["model"]["file"]
    if sums[model_name] != b.manifest["model"]["sha256"]:
        raise ShipError(f"{bundle_dir}: model changed while reading it")
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", b.name)
    rid = f"{safe}-{sums[model_name][:12]}-{sums[MANIFEST][:8]}"
    staging = f"{rid}.{secrets.token_hex(4)}"
    with tempfile.TemporaryDirectory(prefix="ferry-ship-") as td:
        sums_file = Path(td) / SUMS
        sums_file.write_text("".join(f"{h}  {n}\n" for n, h in sums.items()))
        log.info("ship: %s -> %s (release %s)", root, target, rid)
        with _holding(target, cfg, create) as prepared:
            if prepared.get("created"):
                log.info("ship: created %s (--create)", target)
            _remote(target, cfg, "prepare", target.path, staging)
            _upload(target, cfg, files + [sums_file], staging)
            state = _remote(target, cfg, "commit", target.path, rid, staging, *_reader(target, cfg))
    state["release"] = rid
    state["dest"] = str(target)
    if prepared.get("created"):
        state["created"] = True
    log.info("ship: %s current -> %s (previous %s)", target, state.get("current"), state.get("previous"))
    return state


def rollback(dest: str, cfg: ShipConfig = ShipConfig()) -> dict[str, Any]:
    """Make the previous release current again, after checking its checksums and loading it with the robot's
    reader; a release that fails either is refused and ``current`` is left as it is."""
    target = Target.parse(dest)
    with _holding(target, cfg, None):
        state = _remote(target, cfg, "rollback", target.path, *_reader(target, cfg))
    state["dest"] = str(target)
    log.info("ship: rolled back %s: current -> %s (previous %s)", target, state.get("current"), state.get("previous"))
    return state


def status(dest: str, cfg: ShipConfig = ShipConfig()) -> dict[str, Any]:
    target = Target.parse(dest)
    return {**_remote(target, cfg, "status", target.path), "dest": str(target)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ferry-ship", description=__doc__.splitlines()[0])
    ap.add_argument("--to", required=True, metavar="DEST", help="local folder or [user@]host:path")
    ap.add_argument("--bundle", default=DEFAULT_BUNDLE, help="release bundle folder (model.onnx + manifest.json)")
    ap.add_argument("--create", action="store_true", help="create DEST if it does not exist yet")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--rollback", action="store_true", help="make the previous release current again (verified)")
    g.add_argument("--status", action="store_true", help="print current/previous/releases at DEST")
    ap.add_argument("--ssh-config", help="ssh -F FILE (host alias, port, identity, known_hosts)")
    ap.add_argument("--bwlimit", type=int, metavar="KBITS", help="limit the upload to KBITS Kbit/s (scp -l)")
    ap.add_argument("--runtime", metavar="WHEEL", help="also install this ferry_robot-*.whl (nox -s wheel) at "
                    "DEST/runtime/lib with the robot's Python; the robot runs it with PYTHONPATH=DEST/runtime/lib")
    ap.add_argument("--remote-python", default="python3", metavar="CMD",
                    help="the robot's Python that has ferry_robot, for its bundle reader (default: python3)")
    args = ap.parse_args(argv)
    setup_logging()
    try:
        cfg = ShipConfig(ssh_config=args.ssh_config, bwlimit_kbits=args.bwlimit, remote_python=args.remote_python)
        if args.rollback:
            state = rollback(args.to, cfg)
        elif args.status:
            state = status(args.to, cfg)
        else:
            state = ship(args.bundle, args.to, cfg, create=args.create, runtime=args.runtime)
    except ShipInputError as e:
        log.error("ship: %s", e)
        return 2
    except (ShipError, OSError) as e:
        log.error("ship: %s", e)
        return 1
    print(json.dumps(state))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
