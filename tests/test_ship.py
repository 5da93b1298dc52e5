"""Shipping: to a local folder and over a real sshd on loopback (keys generated here, host key checked through a
known_hosts file — never StrictHostKeyChecking=no), including a kill mid-transfer, a checksum mismatch on the
receiving side and a wrong host key, each leaving the previous release current."""

import getpass
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from export import ship as shipmod
from export.ship import ShipConfig, ShipError, rollback, ship, status
from ferry_robot.bundle import load_bundle

REPO = Path(__file__).resolve().parents[1]
SSHD = Path("/usr/sbin/sshd")


def make_bundle(root: Path, name: str, payload: bytes) -> Path:
    """A minimal valid bundle (the reader checks the manifest and the model's size + sha256, not the ONNX graph)."""
    import hashlib

    root.mkdir(parents=True)
    (root / "model.onnx").write_bytes(payload)
    m = {"format": "ferry.release/1", "name": name,
         "model": {"file": "model.onnx", "sha256": hashlib.sha256(payload).hexdigest(), "size_bytes": len(payload)},
         "input": {"name": "input", "shape": [-1, 1, 48, 48], "dtype": "float32", "layout": "NCHW", "color": "gray",
                   "size": [48, 48], "interpolation": "area", "scale": 1 / 255, "mean": [0.5], "std": [0.25]},
         "output": {"name": "logits", "kind": "logits"}, "labels": ["a", "b"], "metrics": {"n": 1},
         "profile": {"name": "t", "verdict": "pass"}, "lineage": []}
    (root / "manifest.json").write_text(json.dumps(m))
    return root


@pytest.fixture
def two_bundles(tmp_path):
    return (make_bundle(tmp_path / "b1", "fer-one", b"one" * 1000),
            make_bundle(tmp_path / "b2", "fer-two", b"two" * 1000))


def current_name(dest: Path) -> str:
    return load_bundle(str(dest / "current")).name


# ------------------------------------------------------------------------ local
def test_local_ship_flip_keep_rollback(tmp_path, two_bundles):
    b1, b2 = two_bundles
    dest = tmp_path / "robot"
    s1 = ship(b1, str(dest))
    assert current_name(dest) == "fer-one" and s1["previous"] is None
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
    first = ship(b1, str(dest))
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


def test_refuses_invalid_bundle(tmp_path, two_bundles):
    b1, _ = two_bundles
    (b1 / "model.onnx").write_bytes(b"changed")
    with pytest.raises(ShipError, match="invalid bundle"):
        ship(b1, str(tmp_path / "robot"))
    assert not (tmp_path / "robot").exists()


def test_rollback_without_previous(tmp_path, two_bundles):
    ship(two_bundles[0], str(tmp_path / "robot"))
    with pytest.raises(ShipError, match="no previous release"):
        rollback(str(tmp_path / "robot"))


def test_target_parse():
    assert shipmod.Target.parse("pal@tiago-1:ferry") == shipmod.Target("pal@tiago-1", "ferry")
    assert shipmod.Target.parse("robot:/opt/ferry").host == "robot"
    assert shipmod.Target.parse("/tmp/x:y").host is None  # a slash before the colon: local
    with pytest.raises(ShipError, match="after the colon"):
        shipmod.Target.parse("robot:")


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


def test_ssh_ship_and_rollback(sshd, tmp_path, two_bundles):
    b1, b2 = two_bundles
    dest = tmp_path / "robot home"  # a space: remote paths must be quoted
    cfg = ShipConfig(ssh_config=str(sshd["config"]))
    s1 = ship(b1, f"robot:{dest}", cfg)
    assert current_name(dest) == "fer-one" and s1["dest"] == f"robot:{dest}"
    ship(b2, f"robot:{dest}", cfg)
    assert current_name(dest) == "fer-two"
    rollback(f"robot:{dest}", cfg)
    assert current_name(dest) == "fer-one"
    assert len(status(f"robot:{dest}", cfg)["releases"]) == 2


def test_ssh_checksum_mismatch_keeps_previous(sshd, tmp_path, two_bundles, monkeypatch):
    b1, b2 = two_bundles
    dest = tmp_path / "robot"
    cfg = ShipConfig(ssh_config=str(sshd["config"]))
    first = ship(b1, f"robot:{dest}", cfg)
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


def test_ssh_wrong_host_key_refused(sshd, tmp_path, two_bundles):
    b1, b2 = two_bundles
    dest = tmp_path / "robot"
    ship(b1, f"robot:{dest}", ShipConfig(ssh_config=str(sshd["config"])))
    with pytest.raises(ShipError, match="(?i)host key"):
        ship(b2, f"robot:{dest}", ShipConfig(ssh_config=str(sshd["wrong"])))
    assert current_name(dest) == "fer-one"


def test_ssh_kill_mid_transfer_keeps_previous(sshd, tmp_path, two_bundles):
    b1, _ = two_bundles
    big = make_bundle(tmp_path / "big", "fer-big", os.urandom(3_000_000))
    dest = tmp_path / "robot"
    cfg = str(sshd["config"])
    first = ship(b1, f"robot:{dest}", ShipConfig(ssh_config=cfg))
    # 3 MB at 800 Kbit/s takes ~30 s: kill the whole ship (python, ssh, scp) once the upload is under way
    proc = subprocess.Popen([sys.executable, "-m", "export.ship", "--to", f"robot:{dest}", "--bundle", str(big),
                             "--ssh-config", cfg, "--bwlimit", "800"], cwd=REPO, start_new_session=True,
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
    ship(big, f"robot:{dest}", ShipConfig(ssh_config=cfg))
    assert current_name(dest) == "fer-big"
    assert not any((dest / ".staging").iterdir())
