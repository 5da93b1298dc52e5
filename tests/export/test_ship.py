"""Shipping: to a local folder, through stand-in ssh/scp commands, and over a real sshd on loopback (keys generated
here, host key checked through a known_hosts file — never StrictHostKeyChecking=no), including a kill mid-transfer,
a checksum mismatch on the receiving side, a release the robot's reader refuses, a corrupted previous release at
rollback and a wrong host key, each leaving the previous release current; and the CLI's bad inputs as a table."""

import errno
import getpass
import hashlib
import json
import logging
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from export import ship as shipmod
from export.ship import ShipConfig, ShipError, ShipInputError, rollback, ship, status
from ferry_robot import LABELS
from ferry_robot.bundle import load_bundle

REPO = Path(__file__).resolve().parents[2]
SSHD = Path("/usr/sbin/sshd")
# the robot's Python for the loopback "robots": this interpreter with this checkout's ferry_robot
ROBOT_PY = shlex.join(["env", f"PYTHONPATH={REPO}", sys.executable])


TINY_MODEL = REPO / "tests" / "fixtures" / "tiny_bundle" / "model.onnx"


def make_bundle(root: Path, name: str, payload: bytes) -> Path:
    """A minimal valid bundle: the tiny fixture's model (which the reader loads and test-calls), made distinct per
    ``payload`` through the ONNX doc string."""
    import hashlib

    import onnx

    root.mkdir(parents=True)
    model = onnx.load(str(TINY_MODEL))
    model.doc_string = payload.hex()  # keeps the payload's size (the kill-mid-transfer test needs a large file)
    payload = model.SerializeToString()
    (root / "model.onnx").write_bytes(payload)
    m = {"format": "ferry.release/1", "name": name,
         "model": {"file": "model.onnx", "sha256": hashlib.sha256(payload).hexdigest(), "size_bytes": len(payload)},
         "input": {"name": "input", "shape": [-1, 1, 48, 48], "dtype": "float32", "layout": "NCHW", "color": "gray",
                   "size": [48, 48], "interpolation": "area", "scale": 1 / 255, "mean": [0.5], "std": [0.25]},
         "output": {"name": "logits", "kind": "logits"}, "labels": list(LABELS), "metrics": {"n": 1},
         "profile": {"name": "t", "verdict": "pass"}, "lineage": []}
    (root / "manifest.json").write_text(json.dumps(m))
    return root


@pytest.fixture
def two_bundles(tmp_path):
    return (make_bundle(tmp_path / "b1", "fer-one", b"one" * 1000),
            make_bundle(tmp_path / "b2", "fer-two", b"two" * 1000))


def current_name(dest: Path) -> str:
    return load_bundle(str(dest / "current")).name


def links(dest: Path) -> tuple[str | None, str | None]:
    """(current, previous) symlink targets at dest."""
    return tuple(os.readlink(dest / n) if os.path.islink(dest / n) else None for n in ("current", "previous"))


def rewrite_sums(release: Path) -> None:
    """Recompute SHA256SUMS so a tampered release passes its checksums (only the robot's reader can catch it)."""
    (release / "SHA256SUMS").write_text("".join(f"{hashlib.sha256((release / n).read_bytes()).hexdigest()}  {n}\n"
                                                for n in ("model.onnx", "manifest.json")))


def break_manifest(release: Path) -> None:
    m = json.loads((release / "manifest.json").read_text())
    m["format"] = "ferry.release/0"
    (release / "manifest.json").write_text(json.dumps(m))


# ------------------------------------------------------------------------ local
def test_local_ship_flip_keep_rollback(tmp_path, two_bundles):
    b1, b2 = two_bundles
    dest = tmp_path / "robot"
    s1 = ship(b1, str(dest), create=True)
    assert current_name(dest) == "fer-one" and s1["previous"] is None and s1["created"]
    s2 = ship(b2, str(dest))
    assert current_name(dest) == "fer-two"
    assert s2["previous"] == f"releases/{s1['release']}" and sorted(s2["releases"]) == sorted([s1["release"],
                                                                                               s2["release"]])
    assert os.path.islink(dest / "current") and os.readlink(dest / "current") == f"releases/{s2['release']}"
    r = rollback(str(dest))
    assert current_name(dest) == "fer-one" and r["previous"] == f"releases/{s2['release']}"
    rollback(str(dest))  # rollback of a rollback goes forward again
    assert current_name(dest) == "fer-two"
    again = ship(b2, str(dest))  # same release again: idempotent, no duplicate
    assert again["release"] == s2["release"] and len(again["releases"]) == 2
    assert not any((dest / ".staging").iterdir())
    st = status(str(dest))
    assert st["current"] == f"releases/{s2['release']}"


def test_local_checksum_mismatch_keeps_previous(tmp_path, two_bundles, monkeypatch):
    b1, b2 = two_bundles
    dest = tmp_path / "robot"
    first = ship(b1, str(dest), create=True)
    real = shipmod._upload

    def corrupting(target, cfg, files, staging):
        real(target, cfg, files, staging)
        with open(Path(target.path) / ".staging" / staging / "model.onnx", "r+b") as f:
            f.write(b"X")  # one flipped byte "in transit"

    monkeypatch.setattr(shipmod, "_upload", corrupting)
    with pytest.raises(ShipError, match="checksum mismatch"):
        ship(b2, str(dest))
    assert current_name(dest) == "fer-one"
    assert sorted(os.listdir(dest / "releases")) == [first["release"]]
    assert not any((dest / ".staging").iterdir())


def test_local_release_refused_by_the_robots_reader_keeps_previous(tmp_path, two_bundles, monkeypatch):
    """Staged files that pass their checksums but that the runtime's reader refuses never become current."""
    b1, b2 = two_bundles
    dest = tmp_path / "robot"
    first = ship(b1, str(dest), create=True)
    real = shipmod._upload

    def bad_manifest(target, cfg, files, staging):
        real(target, cfg, files, staging)
        st = Path(target.path) / ".staging" / staging
        break_manifest(st)
        rewrite_sums(st)

    monkeypatch.setattr(shipmod, "_upload", bad_manifest)
    with pytest.raises(ShipError, match=r"robot's bundle reader refuses.*ferry\.release/0.*current release unchanged"):
        ship(b2, str(dest))
    assert current_name(dest) == "fer-one" and links(dest) == (f"releases/{first['release']}", None)
    assert sorted(os.listdir(dest / "releases")) == [first["release"]]
    assert not any((dest / ".staging").iterdir())


@pytest.mark.parametrize("damage, message", [
    ("model_bytes", "fails its checksums"),
    ("no_sums", "no SHA256SUMS"),
    ("manifest_sums_rewritten", "does not load with the robot's bundle reader"),
    ("model_missing", "fails its checksums"),
    ("release_deleted", "is missing"),
])
def test_rollback_refuses_a_broken_previous_release(tmp_path, two_bundles, damage, message):
    b1, b2 = two_bundles
    dest = tmp_path / "robot"
    ship(b1, str(dest), create=True)
    ship(b2, str(dest))
    before = links(dest)
    prev = dest / before[1]
    if damage == "model_bytes":
        with open(prev / "model.onnx", "r+b") as f:
            f.write(b"X")
    elif damage == "no_sums":
        (prev / "SHA256SUMS").unlink()
    elif damage == "manifest_sums_rewritten":
        break_manifest(prev)
        rewrite_sums(prev)
    elif damage == "model_missing":
        (prev / "model.onnx").unlink()
    else:
        shutil.rmtree(prev)
    with pytest.raises(ShipError, match=message) as e:
        rollback(str(dest))
    assert "current release unchanged" in str(e.value) and "\n" not in str(e.value)
    assert links(dest) == before and current_name(dest) == "fer-two"


def test_rollback_to_a_good_previous_release_is_verified_and_flips(tmp_path, two_bundles, monkeypatch):
    b1, b2 = two_bundles
    dest = tmp_path / "robot"
    s1 = ship(b1, str(dest), create=True)
    s2 = ship(b2, str(dest))
    r = rollback(str(dest))
    assert links(dest) == (f"releases/{s1['release']}", f"releases/{s2['release']}") == (r["current"], r["previous"])


def test_missing_destination_needs_create(tmp_path, two_bundles):
    b1, _ = two_bundles
    dest = tmp_path / "robto"  # a typo of an existing robot folder must not become a new one
    with pytest.raises(ShipInputError, match=r"robto does not exist; check the path, or pass --create"):
        ship(b1, str(dest))
    assert not dest.exists()
    (tmp_path / "a-file").write_text("x")
    with pytest.raises(ShipInputError, match="exists and is not a folder"):
        ship(b1, str(tmp_path / "a-file"), create=True)
    state = ship(b1, str(dest), create=True)
    assert state["created"] and current_name(dest) == "fer-one"
    assert "created" not in ship(b1, str(dest))  # an existing folder is used as it is


def test_one_ship_at_a_time_per_dest(tmp_path, two_bundles):
    """While a ship holds DEST's lock, another ship waits for it, then gives up with one line and touches nothing:
    it neither deletes the first ship's staging folder nor moves current."""
    b1, b2 = two_bundles
    dest = tmp_path / "robot"
    ship(b1, str(dest), create=True)
    target = shipmod.Target.parse(str(dest))
    with shipmod._holding(target, ShipConfig(), False):
        (dest / ".staging" / "live.1234").mkdir()  # the holder's upload in progress
        t0 = time.time()
        with pytest.raises(ShipError, match=r"another ship at .* holds its lock \(waited 1 s\)"):
            ship(b2, str(dest), ShipConfig(lock_wait_s=1))
        assert time.time() - t0 >= 0.9
        with pytest.raises(ShipError, match="holds its lock"):
            rollback(str(dest), ShipConfig(lock_wait_s=1))
        assert (dest / ".staging" / "live.1234").is_dir() and current_name(dest) == "fer-one"
        assert status(str(dest))["current"] == links(dest)[0]  # reading the state needs no lock
    # the holder is gone (its lock with it): the next ship runs, and clears the staging it left
    ship(b2, str(dest))
    assert current_name(dest) == "fer-two" and not any((dest / ".staging").iterdir())


def test_a_killed_lock_holder_leaves_no_stale_lock(tmp_path, two_bundles):
    b1, b2 = two_bundles
    dest = tmp_path / "robot"
    ship(b1, str(dest), create=True)
    holder = subprocess.Popen(["sh", "-c", shipmod.REMOTE_SH, "ferry-ship", "hold", str(dest), "0", "5"],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked=1"
    holder.kill()
    holder.wait()
    ship(b2, str(dest), ShipConfig(lock_wait_s=5))
    assert current_name(dest) == "fer-two"


@pytest.mark.parametrize("names", ["dst", "src"])  # sendfile's ENOSPC may carry the source's name: still the robot's
def test_local_upload_oserror_is_one_line_and_leaves_no_staging(tmp_path, two_bundles, monkeypatch, names):
    b1, b2 = two_bundles
    dest = tmp_path / "robot"
    first = ship(b1, str(dest), create=True)
    real_copy = shutil.copyfile
    copied = []

    def disk_full(src, dst, *a, **kw):
        if copied:  # the first file lands, the second hits a full disk
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(dst if names == "dst" else src))
        copied.append(dst)
        return real_copy(src, dst, *a, **kw)

    monkeypatch.setattr(shipmod.shutil, "copyfile", disk_full)
    with pytest.raises(ShipError, match=f"upload failed writing {dest}/.staging/.*"
                                        "\\(No space left on device") as e:
        ship(b2, str(dest))
    assert str(b2) not in str(e.value)  # the bundle is fine: the message does not blame it
    assert "\n" not in str(e.value) and "current release is unchanged" in str(e.value)
    assert copied and not any((dest / ".staging").iterdir())  # the half upload is gone
    assert links(dest) == (f"releases/{first['release']}", None)


@pytest.mark.parametrize("file, message", [
    ("weights/model.onnx", "bare file name"),  # the runtime's reader refuses it here already
    ("SHA256SUMS", "collides"),
])
def test_refuses_a_manifest_whose_model_is_not_a_bare_name(tmp_path, file, message):
    b = make_bundle(tmp_path / "b", "fer-sub", b"sub" * 100)
    target = b / file
    target.parent.mkdir(parents=True, exist_ok=True)
    os.replace(b / "model.onnx", target)
    m = json.loads((b / "manifest.json").read_text())
    m["model"]["file"] = file
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ShipInputError, match=message):
        ship(b, str(tmp_path / "robot"), create=True)
    assert not (tmp_path / "robot").exists()


def test_ships_every_file_the_manifest_names(tmp_path):
    """A bundle with its face detector (and licence): the release holds them all and the robot's reader accepts it."""
    b = make_bundle(tmp_path / "b", "fer-det", b"det" * 100)
    det = b"yunet" * 200
    (b / "yunet.onnx").write_bytes(det)
    (b / "yunet.LICENSE").write_text("MIT\n")
    m = json.loads((b / "manifest.json").read_text())
    m["detector"] = {"name": "yunet", "file": "yunet.onnx", "sha256": hashlib.sha256(det).hexdigest(),
                     "size_bytes": len(det), "license_file": "yunet.LICENSE", "input_width": 640,
                     "score_threshold": 0.6, "nms_threshold": 0.3}
    (b / "manifest.json").write_text(json.dumps(m))
    dest = tmp_path / "robot"
    state = ship(b, str(dest), create=True)
    release = dest / "releases" / state["release"]
    assert sorted(os.listdir(release)) == ["SHA256SUMS", "manifest.json", "model.onnx", "yunet.LICENSE",
                                           "yunet.onnx"]
    got = load_bundle(str(dest / "current"))
    assert Path(got.detector_path).read_bytes() == det
    assert "yunet.onnx" in (release / "SHA256SUMS").read_text()


def test_refuses_invalid_bundle(tmp_path, two_bundles):
    b1, _ = two_bundles
    (b1 / "model.onnx").write_bytes(b"changed")
    with pytest.raises(ShipInputError, match="invalid bundle"):
        ship(b1, str(tmp_path / "robot"), create=True)
    assert not (tmp_path / "robot").exists()


def test_rollback_without_previous(tmp_path, two_bundles):
    ship(two_bundles[0], str(tmp_path / "robot"), create=True)
    with pytest.raises(ShipError, match="no previous release"):
        rollback(str(tmp_path / "robot"))


def test_target_parse():
    assert shipmod.Target.parse("pal@tiago-1:ferry") == shipmod.Target("pal@tiago-1", "ferry")
    assert shipmod.Target.parse("robot:/opt/ferry").host == "robot"
    assert shipmod.Target.parse("/tmp/x:y").host is None  # a slash before the colon: local
    assert shipmod.Target.parse("robot:-x").path == "./-x"  # a remote path is never read as an option
    with pytest.raises(ShipInputError, match="after the colon"):
        shipmod.Target.parse("robot:")
    for host in ("-oProxyCommand=id", "-F.evil", "-p22", "--"):
        with pytest.raises(ShipInputError, match="starts with '-'"):
            shipmod.Target.parse(f"{host}:ferry")


def test_a_dash_host_never_reaches_ssh(tmp_path, two_bundles, monkeypatch):
    def no_subprocess(*a, **kw):
        raise AssertionError(f"subprocess called: {a}")

    monkeypatch.setattr(shipmod.subprocess, "run", no_subprocess)
    for call in (lambda: ship(two_bundles[0], "-oProxyCommand=id:ferry", create=True),
                 lambda: rollback("-oProxyCommand=id:ferry"), lambda: status("-oProxyCommand=id:ferry")):
        with pytest.raises(ShipInputError, match="starts with '-'"):
            call()


# ------------------------------------------------------------------------ the CLI's bad inputs
def _cli_cases():
    # (name, argv with {b1}/{b2}/{robot}/{missing}/{shipped2} placeholders, exit status, message fragment)
    return [
        ("dash host", ["--to=-oProxyCommand=id:ferry", "--bundle", "{b1}"], 2, "starts with '-'"),
        ("dash host, rollback", ["--to=-oProxyCommand=id:ferry", "--rollback"], 2, "starts with '-'"),
        ("empty --to", ["--to=", "--bundle", "{b1}"], 2, "--to is empty"),
        ("host without path", ["--to", "robot:", "--bundle", "{b1}"], 2, "give a folder after the colon"),
        ("mistyped folder", ["--to", "{missing}", "--bundle", "{b1}"], 2, "pass --create"),
        ("no bundle", ["--to", "{robot}", "--bundle", "{missing}", "--create"], 2, "invalid bundle"),
        ("bundle tampered", ["--to", "{robot}", "--bundle", "{bad}", "--create"], 2, "sha256"),
        ("bwlimit 0", ["--to", "{robot}", "--bundle", "{b1}", "--bwlimit", "0"], 2, "--bwlimit must be > 0"),
        ("ssh config missing", ["--to", "robot:x", "--ssh-config", "{missing}"], 2, "--ssh-config"),
        ("remote python unparsable", ["--to", "{robot}", "--remote-python", "'python3"], 2, "--remote-python"),
        ("remote python empty", ["--to", "{robot}", "--remote-python", ""], 2, "--remote-python is empty"),
        ("rollback, nothing there", ["--to", "{missing}", "--rollback"], 1, "nothing shipped there yet"),
        ("rollback, no previous", ["--to", "{shipped1}", "--rollback"], 1, "no previous release"),
        ("rollback, corrupted previous", ["--to", "{shipped2}", "--rollback"], 1, "fails its checksums"),
        ("status of nothing", ["--to", "{missing}", "--status"], 2, "nothing was shipped there; check the path"),
        ("first ship with --create", ["--to", "{missing}", "--bundle", "{b1}", "--create"], 0, "created"),
    ]


@pytest.fixture(scope="module")
def cli_world(tmp_path_factory):
    """Bundles and two robots, shared by the CLI cases (every case checks that it moved no robot's current):
    ``shipped1`` has one release, ``shipped2`` two, with the previous one's model corrupted on disk."""
    root = tmp_path_factory.mktemp("cli")
    b1, b2 = make_bundle(root / "b1", "fer-one", b"one" * 1000), make_bundle(root / "b2", "fer-two", b"two" * 1000)
    bad = make_bundle(root / "bad", "fer-bad", b"bad" * 100)
    (bad / "model.onnx").write_bytes(b"tampered")
    shipped1, shipped2 = root / "one", root / "two"
    ship(b1, str(shipped1), create=True)
    ship(b1, str(shipped2), create=True)
    ship(b2, str(shipped2))
    with open(shipped2 / os.readlink(shipped2 / "previous") / "model.onnx", "r+b") as f:
        f.write(b"X")
    return {"b1": b1, "b2": b2, "bad": bad, "shipped1": shipped1, "shipped2": shipped2}


@pytest.mark.parametrize("name, argv, code, fragment", _cli_cases(), ids=[c[0] for c in _cli_cases()])
def test_cli_bad_inputs(tmp_path, cli_world, caplog, capsys, name, argv, code, fragment):
    shipped = (cli_world["shipped1"], cli_world["shipped2"])
    before = {p: links(p) for p in shipped}
    (tmp_path / "robot").mkdir()
    subs = {**cli_world, "robot": tmp_path / "robot", "missing": tmp_path / "nope"}
    args = [a.format(**subs) for a in argv]
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="export.ship"):
        assert shipmod.main(args) == code, caplog.text
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    if code:
        assert len(errors) == 1 and "\n" not in errors[0] and fragment in errors[0], errors
        assert capsys.readouterr().out == ""
    else:
        assert not errors and fragment in caplog.text
        json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {p: links(p) for p in shipped} == before  # a failed command moves no robot's current


# ------------------------------------------------------------------------ stand-in ssh/scp (the remote code path)
FAKE_SSH = r"""#!/bin/sh
# stand-in for ssh: [options] -- HOST COMMAND -> runs COMMAND here (stdin passed through), as sshd would
# one log line per call, whatever newlines the remote command holds
{ printf '%s' "$*" | tr '\n' ' '; echo; } >> "$FAKE_SSH_LOG"
while [ $# -gt 0 ]; do case "$1" in --) shift; break ;; -o|-F|-l) shift 2 ;; -*) shift ;; *) break ;; esac; done
shift  # HOST
exec sh -c "$*"
"""
FAKE_SCP = r"""#!/bin/sh
# stand-in for scp: [options] -- FILES... HOST:DIR/ -> cp FILES DIR
printf 'scp %s
' "$*" >> "$FAKE_SSH_LOG"
while [ $# -gt 0 ]; do case "$1" in --) shift; break ;; -o|-F|-l) shift 2 ;; -*) shift ;; *) break ;; esac; done
eval "dest=\${$#}"
n=$#; i=1
for f in "$@"; do [ "$i" -lt "$n" ] && cp -- "$f" "${dest#*:}"; i=$((i + 1)); done
exit 0
"""


@pytest.fixture
def fake_ssh(tmp_path, monkeypatch):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name, text in (("ssh", FAKE_SSH), ("scp", FAKE_SCP)):
        (bin_dir / name).write_text(text)
        os.chmod(bin_dir / name, 0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("FAKE_SSH_LOG", str(tmp_path / "ssh.log"))
    return tmp_path / "ssh.log"


def test_remote_path_verifies_with_the_robots_python(tmp_path, two_bundles, fake_ssh):
    b1, b2 = two_bundles
    dest = tmp_path / "robot home"  # a space: remote paths must be quoted
    cfg = ShipConfig(remote_python=ROBOT_PY)
    with pytest.raises(ShipInputError, match="pass --create"):
        ship(b1, f"robot:{dest}", cfg)
    s1 = ship(b1, f"robot:{dest}", cfg, create=True)
    ship(b2, f"robot:{dest}", cfg)
    assert current_name(dest) == "fer-two"
    calls = fake_ssh.read_text().splitlines()
    ssh_calls = [c for c in calls if not c.startswith("scp ")]
    assert ssh_calls and all(" -- robot " in c for c in ssh_calls), calls  # the host always comes after "--"
    assert all(" -- " in c for c in calls if c.startswith("scp "))
    # a robot whose Python lacks the runtime: the release is not made current
    before = links(dest)
    with pytest.raises(ShipError, match=r"robot's bundle reader refuses.*/nonexistent/python3"):
        ship(make_bundle(tmp_path / "b3", "fer-three", b"three" * 100), f"robot:{dest}",
             ShipConfig(remote_python="/nonexistent/python3"))
    assert links(dest) == before
    # rollback there: a corrupted previous release is refused, a good one is verified and made current
    prev = dest / before[1]
    break_manifest(prev)
    rewrite_sums(prev)
    with pytest.raises(ShipError, match="does not load with the robot's bundle reader"):
        rollback(f"robot:{dest}", cfg)
    assert links(dest) == before
    shutil.rmtree(prev)
    shutil.copytree(b1, prev)
    rewrite_sums(prev)
    r = rollback(f"robot:{dest}", cfg)
    assert current_name(dest) == "fer-one" and r["current"] == f"releases/{s1['release']}"


def test_remote_upload_failure_discards_its_staging(tmp_path, two_bundles, fake_ssh, monkeypatch):
    b1, b2 = two_bundles
    dest = tmp_path / "robot"
    cfg = ShipConfig(remote_python=ROBOT_PY)
    ship(b1, f"robot:{dest}", cfg, create=True)
    (tmp_path / "bin" / "scp").write_text("#!/bin/sh\necho 'scp: write failed: No space left on device' >&2\n"
                                          "exit 1\n")
    with pytest.raises(ShipError, match="upload failed.*No space left.*current release is unchanged"):
        ship(b2, f"robot:{dest}", cfg)
    assert current_name(dest) == "fer-one" and not any((dest / ".staging").iterdir())


# ------------------------------------------------------------------------ ssh on loopback
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def sshd(tmp_path_factory):
    if not SSHD.exists():
        pytest.skip("/usr/sbin/sshd is missing (apt-get install openssh-server)")
    for tool in ("ssh", "scp", "ssh-keygen"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is missing (apt-get install openssh-client)")
    if os.geteuid() == 0 and not Path("/run/sshd").is_dir():
        os.makedirs("/run/sshd", mode=0o755, exist_ok=True)  # sshd's privilege-separation directory
    d = tmp_path_factory.mktemp("sshd")
    for key in ("host_key", "client_key", "other_host_key"):
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-C", key, "-f", str(d / key)], check=True)
    (d / "authorized_keys").write_text((d / "client_key.pub").read_text())
    os.chmod(d / "authorized_keys", 0o600)
    port, user = _free_port(), getpass.getuser()
    (d / "sshd_config").write_text(f"""Port {port}
ListenAddress 127.0.0.1
HostKey {d}/host_key
PidFile {d}/sshd.pid
AuthorizedKeysFile {d}/authorized_keys
PubkeyAuthentication yes
PasswordAuthentication no
KbdInteractiveAuthentication no
PermitRootLogin prohibit-password
AllowUsers {user}
StrictModes no
UsePAM no
Subsystem sftp internal-sftp
LogLevel ERROR
""")
    log = open(d / "sshd.log", "w")
    proc = subprocess.Popen([str(SSHD), "-D", "-e", "-f", str(d / "sshd_config")], stdout=log, stderr=log)
    deadline = time.time() + 10
    while time.time() < deadline:
        if proc.poll() is not None:
            pytest.skip(f"sshd exited with {proc.returncode}: {(d / 'sshd.log').read_text()[-500:]}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            break
        except OSError:
            time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail("sshd did not start listening within 10 s")
    host_pub = (d / "host_key.pub").read_text().split()
    (d / "known_hosts").write_text(f"[127.0.0.1]:{port} {host_pub[0]} {host_pub[1]}\n")
    other = (d / "other_host_key.pub").read_text().split()
    (d / "wrong_known_hosts").write_text(f"[127.0.0.1]:{port} {other[0]} {other[1]}\n")

    def config(known_hosts: str) -> Path:
        p = d / f"ssh_config_{known_hosts}"
        p.write_text(f"""Host robot
    HostName 127.0.0.1
    Port {port}
    User {user}
    IdentityFile {d}/client_key
    IdentitiesOnly yes
    UserKnownHostsFile {d}/{known_hosts}
    GlobalKnownHostsFile /dev/null
    StrictHostKeyChecking yes
""")
        return p

    yield {"config": config("known_hosts"), "wrong": config("wrong_known_hosts"), "dir": d}
    proc.terminate()  # by PID: only the sshd this fixture started
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    log.close()


@pytest.mark.slow
def test_ssh_ship_and_rollback(sshd, tmp_path, two_bundles):
    b1, b2 = two_bundles
    dest = tmp_path / "robot home"  # a space: remote paths must be quoted
    cfg = ShipConfig(ssh_config=str(sshd["config"]), remote_python=ROBOT_PY)
    s1 = ship(b1, f"robot:{dest}", cfg, create=True)
    assert current_name(dest) == "fer-one" and s1["dest"] == f"robot:{dest}"
    ship(b2, f"robot:{dest}", cfg)
    assert current_name(dest) == "fer-two"
    rollback(f"robot:{dest}", cfg)
    assert current_name(dest) == "fer-one"
    assert len(status(f"robot:{dest}", cfg)["releases"]) == 2


@pytest.mark.slow
def test_ssh_checksum_mismatch_keeps_previous(sshd, tmp_path, two_bundles, monkeypatch):
    b1, b2 = two_bundles
    dest = tmp_path / "robot"
    cfg = ShipConfig(ssh_config=str(sshd["config"]), remote_python=ROBOT_PY)
    first = ship(b1, f"robot:{dest}", cfg, create=True)
    real = shipmod._upload

    def corrupting(target, cfg_, files, staging):
        real(target, cfg_, files, staging)
        with open(dest / ".staging" / staging / "model.onnx", "ab") as f:  # loopback: the "robot" disk is ours
            f.write(b"garbage")

    monkeypatch.setattr(shipmod, "_upload", corrupting)
    with pytest.raises(ShipError, match="checksum mismatch"):
        ship(b2, f"robot:{dest}", cfg)
    assert current_name(dest) == "fer-one"
    assert sorted(os.listdir(dest / "releases")) == [first["release"]]


@pytest.mark.slow
def test_ssh_wrong_host_key_refused(sshd, tmp_path, two_bundles):
    b1, b2 = two_bundles
    dest = tmp_path / "robot"
    ship(b1, f"robot:{dest}", ShipConfig(ssh_config=str(sshd["config"]), remote_python=ROBOT_PY), create=True)
    with pytest.raises(ShipError, match="(?i)host key"):
        ship(b2, f"robot:{dest}", ShipConfig(ssh_config=str(sshd["wrong"]), remote_python=ROBOT_PY))
    assert current_name(dest) == "fer-one"


@pytest.mark.slow
def test_ssh_kill_mid_transfer_keeps_previous(sshd, tmp_path, two_bundles):
    b1, _ = two_bundles
    big = make_bundle(tmp_path / "big", "fer-big", os.urandom(3_000_000))
    dest = tmp_path / "robot"
    cfg = str(sshd["config"])
    first = ship(b1, f"robot:{dest}", ShipConfig(ssh_config=cfg, remote_python=ROBOT_PY), create=True)
    # 3 MB at 800 Kbit/s takes ~30 s: kill the whole ship (python, ssh, scp) once the upload is under way
    proc = subprocess.Popen([sys.executable, "-m", "export.ship", "--to", f"robot:{dest}", "--bundle", str(big),
                             "--ssh-config", cfg, "--bwlimit", "800", "--remote-python", ROBOT_PY], cwd=REPO,
                            start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120  # generous: a loaded CI machine starts python slowly
    staged = None
    while time.time() < deadline and proc.poll() is None:
        hits = list((dest / ".staging").glob("fer-big-*/model.onnx"))
        if hits and hits[0].stat().st_size > 100_000:
            staged = hits[0]
            break
        time.sleep(0.05)
    assert staged is not None, f"upload never started: {proc.communicate()}"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    assert staged.stat().st_size < 3_000_000  # really killed mid-transfer
    assert current_name(dest) == "fer-one"
    assert sorted(os.listdir(dest / "releases")) == [first["release"]]
    # the next ship cleans the stale staging folder and succeeds
    ship(big, f"robot:{dest}", ShipConfig(ssh_config=cfg, remote_python=ROBOT_PY))
    assert current_name(dest) == "fer-big"
    assert not any((dest / ".staging").iterdir())


@pytest.fixture(scope="module")
def runtime_wheel(tmp_path_factory):
    from export.runtime_wheel import build

    return build(tmp_path_factory.mktemp("dist"), bundle=None)


@pytest.mark.slow
def test_ship_brings_the_runtime_along(tmp_path, two_bundles, runtime_wheel):
    """--runtime installs the wheel at DEST/runtime/lib with the robot's Python; the reader then checks with it."""
    import ferry_robot

    b1, _ = two_bundles
    dest = tmp_path / "robot"
    state = ship(b1, str(dest), ShipConfig(), create=True, runtime=runtime_wheel)
    assert state["runtime"] == ferry_robot.__version__ and current_name(dest) == "fer-one"
    assert (dest / "runtime" / "lib" / "ferry_robot" / "release").is_dir() is False  # built --no-bundle
    assert (dest / "runtime" / "lib" / "ferry_robot" / "ros_node.py").is_file()
    assert status(str(dest))["runtime"] == ferry_robot.__version__
    assert not list((dest / ".staging").iterdir())  # the wheel's staging is gone
    # the robot's Python finds the shipped runtime first
    r = subprocess.run([sys.executable, "-c", "import ferry_robot; print(ferry_robot.__file__)"],
                       env={**os.environ, "PYTHONPATH": str(dest / "runtime" / "lib")}, capture_output=True, text=True,
                       cwd=str(tmp_path))  # as on the robot: no checkout in the working directory
    assert r.stdout.strip().startswith(str(dest / "runtime" / "lib"))


def test_ship_runtime_refuses_a_file_that_is_not_the_wheel(tmp_path, two_bundles):
    other = tmp_path / "numpy-1.0-py3-none-any.whl"
    other.write_bytes(b"x")
    with pytest.raises(ShipInputError, match="ferry_robot-"):
        ship(two_bundles[0], str(tmp_path / "robot"), ShipConfig(), create=True, runtime=other)


def test_a_bundle_checked_with_a_newer_runtime_is_refused_with_the_upgrade(tmp_path):
    b = make_bundle(tmp_path / "b", "fer-new", b"new" * 100)
    m = json.loads((b / "manifest.json").read_text())
    m["runtime"] = {"name": "ferry-robot", "version": "99.0.0"}
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ShipInputError, match=r"checked with ferry-robot 99\.0\.0.*older.*--runtime"):
        ship(b, str(tmp_path / "robot"), ShipConfig(), create=True)
