"""``nox -s ship -- --to DEST``: install a release bundle on a robot, atomically, keeping earlier releases.

``python -m export.ship --to DEST [--bundle models/release/fer2013] [--rollback] [--status]
[--ssh-config FILE] [--bwlimit KBITS]``

DEST is a local folder or ``[user@]host:path`` (OpenSSH's ``ssh``/``scp``; host keys are checked as your ssh
config says — this tool never turns that off; it adds ``BatchMode=yes`` so it never prompts). Layout at DEST::

    releases/<name>-<model sha256[:12]>-<manifest sha256[:8]>/{model.onnx, manifest.json, SHA256SUMS}
    current  -> releases/<id>     (what the robot loads)
    previous -> releases/<id>     (what --rollback returns to)
    .staging/<id>.<token>/        (uploads in progress)

A ship: (1) verify the bundle here (``ferry_robot.bundle.load_bundle``); (2) upload to a fresh staging folder;
(3) on the receiving side, ``sha256sum -c`` the staged files against the sums computed here; (4) rename the staging
folder into ``releases/``; (5) point ``previous`` at the old release and flip ``current`` with ``rename(2)`` of a
new symlink over it. Until step 5 the robot's ``current`` is untouched, so a ship killed or failing anywhere leaves
the robot on its previous release; stale staging folders are removed by the next ship. ``--rollback`` swaps
``current`` and ``previous``. Both sides run the same POSIX sh script (GNU coreutils: ``sha256sum``, ``mv -T``).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import secrets
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ferry.io import sha256_file
from ferry_robot.bundle import MANIFEST, BundleError, load_bundle

log = logging.getLogger(__name__)
SUMS = "SHA256SUMS"
DEFAULT_BUNDLE = "models/release/fer2013"

# One script for both sides: ``sh -c SCRIPT ferry-ship CMD ROOT ...`` here, ``ssh HOST sh -s -- CMD ROOT ...`` there.
REMOTE_SH = r"""
set -eu
cmd=$1; root=$2
die() { echo "ferry-ship: $*" >&2; exit 3; }
flip() {  # flip current to releases/$1, previous to the old current (previous first: a kill between is harmless)
    new="releases/$1"
    old=$(readlink current 2>/dev/null || true)
    if [ -n "$old" ] && [ "$old" != "$new" ]; then
        ln -sfn "$old" .previous.new && mv -Tf .previous.new previous
    fi
    ln -sfn "$new" .current.new && mv -Tf .current.new current
}
if [ "$cmd" = prepare ]; then mkdir -p "$root/releases" "$root/.staging"; fi
if ! cd "$root" 2>/dev/null; then
    [ "$cmd" = status ] && exit 0
    die "$root does not exist (nothing shipped there yet)"
fi
case "$cmd" in
prepare)  # prepare ROOT STAGING_NAME
    for d in .staging/* .staging/.[!.]*; do [ -e "$d" ] && rm -rf -- "$d"; done  # stale uploads of killed ships
    mkdir -- ".staging/$3"
    ;;
commit)  # commit ROOT ID STAGING_NAME
    id=$3; st=".staging/$4"
    [ -d "$st" ] || die "staging folder $root/$st is missing"
    (cd "$st" && sha256sum -c --strict --quiet SHA256SUMS) || { rm -rf -- "$st"; die "checksum mismatch in $root/$st; staged files discarded, current release unchanged"; }
    if [ -d "releases/$id" ]; then
        (cd "releases/$id" && sha256sum -c --strict --quiet SHA256SUMS) || die "releases/$id exists but fails its checksums; remove it by hand"
        rm -rf -- "$st"
    else
        mv -T -- "$st" "releases/$id"
    fi
    flip "$id"
    ;;
rollback)
    prev=$(readlink previous 2>/dev/null) || die "no previous release at $root (nothing to roll back to)"
    [ -d "$prev" ] || die "previous release $prev is missing at $root"
    cur=$(readlink current 2>/dev/null || true)
    ln -sfn "$prev" .current.new && mv -Tf .current.new current
    if [ -n "$cur" ]; then ln -sfn "$cur" .previous.new && mv -Tf .previous.new previous; fi
    ;;
status)
    ;;
*) die "unknown command $cmd" ;;
esac
printf 'current=%s\n' "$(readlink current 2>/dev/null || true)"
printf 'previous=%s\n' "$(readlink previous 2>/dev/null || true)"
for r in releases/*; do [ -d "$r" ] && printf 'release=%s\n' "${r#releases/}"; done
exit 0
"""


class ShipError(RuntimeError):
    """A ship or rollback failed; the robot's ``current`` release is unchanged unless the message says otherwise."""


@dataclass(frozen=True)
class Target:
    host: str | None  # [user@]host for ssh, None for a local folder
    path: str

    @classmethod
    def parse(cls, dest: str) -> "Target":
        """scp's rule: ``[user@]host:path`` when a colon comes before any slash; otherwise a local path."""
        m = re.match(r"^([^/:]+):(.*)$", dest)
        if m and not Path(dest).exists():
            if not m.group(2):
                raise ShipError(f"--to {dest!r}: give a folder after the colon, e.g. {m.group(1)}:ferry")
            return cls(m.group(1), m.group(2))
        return cls(None, str(Path(dest).resolve()))

    def __str__(self) -> str:
        return f"{self.host}:{self.path}" if self.host else self.path


@dataclass(frozen=True)
class ShipConfig:
    ssh_config: str | None = None  # ssh -F FILE (Host, Port, IdentityFile, UserKnownHostsFile ...)
    bwlimit_kbits: int | None = None  # scp -l (Kbit/s), for a robot on Wi-Fi
    connect_timeout_s: int = 10
    timeout_s: float = 600.0

    def __post_init__(self) -> None:
        if self.bwlimit_kbits is not None and self.bwlimit_kbits <= 0:
            raise ShipError(f"bwlimit must be > 0 Kbit/s, got {self.bwlimit_kbits}")
        if self.ssh_config is not None and not Path(self.ssh_config).is_file():
            raise ShipError(f"ssh config {self.ssh_config} does not exist")

    def ssh_opts(self) -> list[str]:
        opts = ["-o", "BatchMode=yes", "-o", f"ConnectTimeout={self.connect_timeout_s}",
                "-o", "ServerAliveInterval=5", "-o", "ServerAliveCountMax=3"]
        return (["-F", self.ssh_config] if self.ssh_config else []) + opts


def _remote(target: Target, cfg: ShipConfig, *args: str) -> dict[str, Any]:
    if target.host is None:
        cmd = ["sh", "-c", REMOTE_SH, "ferry-ship", *args]
        proc = subprocess.run(cmd, input=None, capture_output=True, text=True, timeout=cfg.timeout_s)
    else:
        remote = "sh -s -- " + " ".join(shlex.quote(a) for a in args)
        cmd = ["ssh", *cfg.ssh_opts(), target.host, remote]
        proc = subprocess.run(cmd, input=REMOTE_SH, capture_output=True, text=True, timeout=cfg.timeout_s)
    if proc.returncode != 0:
        raise ShipError(f"{target}: {args[0]} failed (exit {proc.returncode}): {proc.stderr.strip()}")
    state: dict[str, Any] = {"releases": []}
    for line in proc.stdout.splitlines():
        k, _, v = line.partition("=")
        if k == "release":
            state["releases"].append(v)
        elif k in ("current", "previous"):
            state[k] = v or None
    return state


def _upload(target: Target, cfg: ShipConfig, files: list[Path], staging: str) -> None:
    """Copy ``files`` into ``ROOT/.staging/<staging>/`` on the target."""
    if target.host is None:
        dst = Path(target.path) / ".staging" / staging
        for f in files:
            shutil.copyfile(f, dst / f.name)
        return
    cmd = ["scp", "-q", *cfg.ssh_opts(), *(["-l", str(cfg.bwlimit_kbits)] if cfg.bwlimit_kbits else []),
           *[str(f) for f in files], f"{target.host}:{target.path.rstrip('/')}/.staging/{staging}/"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=cfg.timeout_s)
    if proc.returncode != 0:
        raise ShipError(f"{target}: upload failed (exit {proc.returncode}): {proc.stderr.strip()}; "
                        f"the current release is unchanged")


def ship(bundle_dir: str | Path, dest: str, cfg: ShipConfig = ShipConfig()) -> dict[str, Any]:
    """Install the bundle at ``dest`` and make it current; returns the target's state after the flip."""
    try:
        b = load_bundle(str(bundle_dir))  # size + sha256 of model.onnx against the manifest
    except BundleError as e:
        raise ShipError(f"refusing to ship an invalid bundle: {e}") from e
    root = Path(b.root)
    files = [Path(b.model_path), root / MANIFEST]
    sums = {f.name: sha256_file(f) for f in files}
    if sums[Path(b.model_path).name] != b.manifest["model"]["sha256"]:
        raise ShipError(f"{bundle_dir}: model changed while reading it")
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", b.name)
    rid = f"{safe}-{sums[Path(b.model_path).name][:12]}-{sums[MANIFEST][:8]}"
    target = Target.parse(dest)
    staging = f"{rid}.{secrets.token_hex(4)}"
    import tempfile

    with tempfile.TemporaryDirectory(prefix="ferry-ship-") as td:
        sums_file = Path(td) / SUMS
        sums_file.write_text("".join(f"{h}  {n}\n" for n, h in sums.items()))
        log.info("ship: %s -> %s (release %s)", root, target, rid)
        _remote(target, cfg, "prepare", target.path, staging)
        _upload(target, cfg, files + [sums_file], staging)
        state = _remote(target, cfg, "commit", target.path, rid, staging)
    state["release"] = rid
    state["dest"] = str(target)
    log.info("ship: %s current -> %s (previous %s)", target, state.get("current"), state.get("previous"))
    return state


def rollback(dest: str, cfg: ShipConfig = ShipConfig()) -> dict[str, Any]:
    target = Target.parse(dest)
    state = _remote(target, cfg, "rollback", target.path)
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
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--rollback", action="store_true", help="make the previous release current again")
    g.add_argument("--status", action="store_true", help="print current/previous/releases at DEST")
    ap.add_argument("--ssh-config", help="ssh -F FILE (host alias, port, identity, known_hosts)")
    ap.add_argument("--bwlimit", type=int, metavar="KBITS", help="limit the upload to KBITS Kbit/s (scp -l)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S", stream=sys.stderr)
    try:
        cfg = ShipConfig(ssh_config=args.ssh_config, bwlimit_kbits=args.bwlimit)
        if args.rollback:
            state = rollback(args.to, cfg)
        elif args.status:
            state = status(args.to, cfg)
        else:
            state = ship(args.bundle, args.to, cfg)
    except (ShipError, subprocess.TimeoutExpired) as e:
        log.error("ship: %s", e)
        return 1
    print(json.dumps(state))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
