"""The ROS node against a real ``rosmaster --core`` on a free loopback port (started and stopped by PID).

Round trip (image in -> annotated image, results JSON and a bounded head command out), bad images skipped with a
warning, a master restart, clean shutdown on SIGINT and on SIGTERM before the master exists.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import xmlrpc.client

import cv2
import pytest

from robot_helpers import TINY_BUNDLE, detectable_face, single_face_frame

pytestmark = [pytest.mark.ros, pytest.mark.slow]  # a real rosmaster and node processes

try:
    import rospy  # noqa: F401
    import rosgraph  # noqa: F401
except ImportError as e:  # pragma: no cover
    pytest.skip("rospy not importable ({}); add Debian's ROS via debian-ros.pth".format(e),
                allow_module_level=True)
if shutil.which("rosmaster") is None:  # pragma: no cover
    pytest.skip("rosmaster not installed (apt-get install python3-rosmaster)", allow_module_level=True)

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
# robot38 runs these tests against the installed ferry-robot wheel: then the node must not import the checkout
INSTALLED = os.environ.get("FERRY_ROBOT_INSTALLED") == "1"
RUNTIME_PATH = [] if INSTALLED else [REPO]
RUNTIME_CWD = HERE if INSTALLED else REPO


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Master:
    def __init__(self, port: int, log_dir: str) -> None:
        self.port, self.log_dir, self.proc = port, log_dir, None
        self.uri = "http://127.0.0.1:{}".format(port)

    def start(self) -> None:
        self.proc = subprocess.Popen(["rosmaster", "--core", "-p", str(self.port)], env=ros_env(self),
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 15
        while time.time() < deadline:
            try:
                xmlrpc.client.ServerProxy(self.uri).getPid("/test")
                return
            except OSError:
                time.sleep(0.1)
        raise RuntimeError("rosmaster did not come up on {}".format(self.uri))

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        self.proc = None


def ros_env(master: Master) -> dict:
    env = dict(os.environ)
    env.update(ROS_MASTER_URI=master.uri, ROS_HOSTNAME="127.0.0.1", ROS_HOME=master.log_dir,
               ROS_LOG_DIR=master.log_dir, PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = os.pathsep.join(RUNTIME_PATH + [HERE] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return env


@pytest.fixture
def master(tmp_path):
    m = Master(free_port(), str(tmp_path))
    m.start()
    yield m
    m.stop()


class Node:
    """The node as a subprocess; a reader thread collects its output so a test can wait for a log line."""

    def __init__(self, master: Master, *params: str) -> None:
        cmd = [sys.executable, "-m", "ferry_robot.ros_node", "--model", TINY_BUNDLE, "_detect_every:=1",
               "_max_age:=30.0", "_master_check:=0.3", "_head_min_interval:=0.0", "_threads:=1"] + list(params)
        self.proc = subprocess.Popen(cmd, env=ros_env(master), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     cwd=RUNTIME_CWD)
        self.lines = []  # type: list
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for raw in iter(self.proc.stdout.readline, b""):
            self.lines.append(raw.decode(errors="replace"))

    @property
    def log(self) -> str:
        return "".join(self.lines)

    def wait_for(self, text: str, timeout: float = 60.0) -> None:
        deadline = time.time() + timeout
        while text not in self.log:
            if self.proc.poll() is not None or time.time() > deadline:
                pytest.fail("node never logged {!r}:\n{}".format(text, self.log[-3000:]))
            time.sleep(0.05)

    def stop(self, sig: int = signal.SIGINT, timeout: float = 20.0):
        if self.proc.poll() is None:
            os.kill(self.proc.pid, sig)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(5)
            pytest.fail("node did not stop within {} s after signal {}:\n{}".format(timeout, sig, self.log[-3000:]))
        self._reader.join(5)
        return self.proc.returncode, self.log


def client(master: Master, image: str, *flags: str) -> dict:
    r = subprocess.run([sys.executable, os.path.join(HERE, "ros_client.py"), "--image", image, "--timeout", "60"]
                       + list(flags), env=ros_env(master), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                       timeout=120)
    assert r.stdout, r.stderr.decode()[-3000:]
    return json.loads(r.stdout.decode().splitlines()[-1])


@pytest.fixture(scope="module")
def face_image(tmp_path_factory) -> str:
    frame, _ = single_face_frame(detectable_face(), (430, 60))  # right of and above the centre
    path = str(tmp_path_factory.mktemp("ros") / "face.png")
    cv2.imwrite(path, frame)
    return path


def test_round_trip_and_bad_frames(master, face_image) -> None:
    node = Node(master)
    try:
        node.wait_for("ferry: tiny-fixture (yunet detector, align off) on")
        out = client(master, face_image, "--want-head", "--bad")
    finally:
        rc, log = node.stop()
    assert out["missing"] == [], (out, log[-3000:])
    a = out["annotated"]
    assert a["encoding"] == "bgr8" and a["shape"] == [480, 640, 3] and a["frame_id"] == "xtion_rgb_optical_frame"
    assert a["changed_pixels"] > 1000  # the overlay was drawn
    res = out["results"]
    assert set(res) >= {"frame", "faces", "timings_ms", "stamp", "frame_id", "main"}
    (face,) = res["faces"]
    assert face["id"] == res["main"] and abs(sum(face["scores"].values()) - 1) < 1e-3
    head = out["head"]
    assert head["joints"] == ["head_1_joint", "head_2_joint"]
    pan, tilt = head["positions"]
    assert -0.12 - 1e-6 <= pan < 0 and 0 < tilt <= 0.12 + 1e-6  # face right/up: turn right, look up; bounded
    assert "skipped a bad image" in log, log[-3000:]  # the warning is throttled: the first one is printed
    bad = int(re.search(r"stopped after \d+ frames \(\d+ stale, (\d+) bad", log).group(1))
    assert bad >= 4, log[-3000:]  # both kinds, unsupported encoding and truncated data, were skipped
    assert rc == 0


def test_survives_master_restart(master, face_image) -> None:
    node = Node(master)
    try:
        node.wait_for("ferry: tiny-fixture (yunet detector, align off) on")
        first = client(master, face_image)
        assert first["missing"] == []
        old_pid = master.proc.pid
        master.stop()
        time.sleep(0.5)
        master.start()
        assert master.proc.pid != old_pid
        node.wait_for("master restarted")
        second = client(master, face_image)  # a fresh peer only finds the node if it registered again
    finally:
        rc, log = node.stop()
    assert second["missing"] == [], log[-3000:]
    assert "master restarted" in log
    assert rc == 0


def test_sigterm_before_master_exists_exits_cleanly(tmp_path) -> None:
    m = Master(free_port(), str(tmp_path))  # never started: init_node blocks in registration
    node = Node(m)
    node.wait_for("waiting for the ROS master")
    t0 = time.time()
    rc, log = node.stop(signal.SIGTERM, timeout=20)
    assert rc == 0, log[-3000:]
    assert "stopped before the master came up" in log
    assert time.time() - t0 < 20


def test_node_started_before_the_master_waits_for_it(tmp_path, face_image) -> None:
    m = Master(free_port(), str(tmp_path))
    node = Node(m)
    try:
        node.wait_for("waiting for the ROS master")
        m.start()
        out = client(m, face_image)
    finally:
        rc, log = node.stop(signal.SIGTERM)
        m.stop()
    assert out["missing"] == [], log[-3000:]
    assert "waiting for the ROS master" in log and rc == 0


LAUNCH_PKG = os.path.join(REPO, "ros")  # ROS_PACKAGE_PATH root that holds ros/ferry_ros (package.xml, launch/)


@pytest.mark.skipif(shutil.which("roslaunch") is None, reason="roslaunch not installed (apt-get install "
                                                               "python3-roslaunch)")
def test_roslaunch_starts_the_node_from_the_launch_file(master, face_image) -> None:
    """`roslaunch ferry_ros emotions.launch` (Debian's roslaunch, a real master): frames in, results out."""
    env = ros_env(master)
    env["ROS_PACKAGE_PATH"] = LAUNCH_PKG
    cmd = ["roslaunch", "ferry_ros", "emotions.launch", "model:=" + TINY_BUNDLE, "python:=" + sys.executable,
           "detect_every:=1", "threads:=1", "max_age:=30.0", "rate:=0", "torso:=false"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=RUNTIME_CWD)
    lines = []  # type: list
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, b"")), daemon=True)
    reader.start()
    try:
        deadline = time.time() + 90
        while b"ferry: tiny-fixture" not in b"".join(lines):
            if proc.poll() is not None or time.time() > deadline:
                pytest.fail("roslaunch never started the node:\n" + b"".join(lines).decode(errors="replace")[-3000:])
            time.sleep(0.1)
        out = client(master, face_image)
        params = xmlrpc.client.ServerProxy(master.uri).getParam("/test", "/ferry_emotion")[2]
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        reader.join(5)
    log = b"".join(lines).decode(errors="replace")
    assert out["missing"] == [], (out, log[-3000:])
    assert out["annotated"]["shape"] == [480, 640, 3]
    assert len(out["results"]["faces"]) == 1 and out["results"]["faces"][0]["label"]
    assert params["detect_every"] == 1 and params["torso_enabled"] is False and params["head_enabled"] is True
    assert params["model"] == TINY_BUNDLE and params["rate"] == 0.0
