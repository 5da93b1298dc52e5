"""ROS 1 node for the Tiago++: camera in, emotions, annotated image, head tracking and a torso response out.

Run (ROS Noetic / Debian's rospy)::

    python3 -m ferry_robot.ros_node _model:=/path/to/bundle [_image_topic:=/xtion/rgb/image_raw] ...

Topics (all names are private parameters, defaults shown):

- ``~rate`` = 0: process at most this many frames per second (0: every frame the worker gets to)
- detector: ``~detector`` = ``yunet`` (the bundle's, else the vendored file; ``haar``: the paper's cascade),
  ``~detect_width`` = -1 (the bundle's), ``~align`` = false (rotate faces upright from YuNet's eye landmarks; see
  docs/bench/robot.md)
- subscribes ``~image_topic`` = ``/xtion/rgb/image_raw`` (sensor_msgs/Image: rgb8, bgr8, mono8, ...)
- subscribes ``~joint_states_topic`` = ``/joint_states`` (sensor_msgs/JointState; the head's current position,
  optional: without it the node integrates its own commands)
- publishes ``~annotated_topic`` = ``/imagesBack`` (sensor_msgs/Image bgr8, the overlay; rendered only while
  someone subscribes)
- publishes ``~results_topic`` = ``/ferry/emotions`` (std_msgs/String): one JSON object per processed frame, the
  CLI's line plus ``stamp`` (s), ``frame_id``, ``main`` (track id of the face the head follows) and ``id`` per face::

      {"frame": n, "stamp": 12.5, "frame_id": "xtion_rgb_optical_frame", "main": 3,
       "faces": [{"id": 3, "box": [x, y, w, h], "label": "happy", "scores": {"angry": 0.01, ...}}],
       "timings_ms": {"detect": .., "preprocess": .., "classify": .., "render": .., "total": ..}}

- publishes ``~head_topic`` = ``/head_controller/command`` (trajectory_msgs/JointTrajectory, head_1_joint (pan,
  + = left) and head_2_joint (tilt, + = up)): keeps the main face (the followed track, else the largest face)
  centred; each command moves at most ``~head_max_step`` rad per joint, stays inside the joint limits, is sent at
  most every ``~head_min_interval`` s and only outside a dead band.
- publishes ``~torso_topic`` = ``/torso_controller/safe_command`` (JointTrajectory, torso_lift_joint): the torso
  "perks up" for happy/surprise and sinks for sad/fear once the main face has held that label for ``~torso_hold``
  s; at most ``~torso_max_step`` m per command, every ``~torso_min_interval`` s, inside ``[torso_min, torso_max]``.

Real-time behaviour: the image callback never blocks: it stores the newest frame in a bounded queue
(``~queue_size``, default 1; older frames are dropped) and one worker thread processes frames, dropping any older
than ``~max_age`` s. Undecodable images are skipped with a (throttled) warning. A watchdog asks the master every
``~master_check`` s whether it still knows this node; after a master restart it registers every publisher,
subscriber and service again, so the node survives ``roscore`` restarts. Signals: ``init_node(disable_signals=True)``
and a deferred handler: SIGINT/SIGTERM only set a flag; a separate thread calls ``rospy.signal_shutdown`` (rospy can
deadlock when its own handler runs during registration), the worker is joined, and the node exits with status 0.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, fields
from typing import Any, Callable, Deque, Dict, List, Optional, Sequence, Tuple

log = logging.getLogger("ferry_robot.ros_node")

HEAD_JOINTS = ("head_1_joint", "head_2_joint")
TORSO_JOINT = "torso_lift_joint"


# ---------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class NodeConfig:
    model: str = ""  # release bundle folder ("" = the committed models/release/current)
    image_topic: str = "/xtion/rgb/image_raw"
    annotated_topic: str = "/imagesBack"
    results_topic: str = "/ferry/emotions"
    head_topic: str = "/head_controller/command"
    torso_topic: str = "/torso_controller/safe_command"
    joint_states_topic: str = "/joint_states"
    threads: int = 2  # ONNX Runtime intra-op threads
    detect_every: int = 3  # detect every k frames, template tracking between
    detector: str = "yunet"  # "yunet" (the bundle's / the vendored file) | "haar" (the paper's cascade)
    detect_width: int = -1  # px frames are downscaled to before detecting (-1: the bundle's / detector's default)
    align: bool = False  # rotate faces upright from YuNet's eye landmarks before classifying
    queue_size: int = 1  # frames waiting for the worker (older ones are dropped)
    max_age: float = 0.5  # s; frames older than this when the worker gets to them are dropped
    master_check: float = 1.0  # s between master liveness checks
    rate: float = 0.0  # Hz: process at most this many frames per second (0 = every frame the worker gets to)
    head_enabled: bool = True
    torso_enabled: bool = True

    @classmethod
    def from_params(cls, get: Callable[[str, Any], Any], prefix: str = "~") -> "NodeConfig":
        return cls(**_read_params(cls, get, prefix))


@dataclass(frozen=True)
class HeadConfig:
    hfov: float = 58.0  # deg, Xtion horizontal field of view
    vfov: float = 45.0  # deg
    gain: float = 0.6  # fraction of the angular error corrected per command
    max_step: float = 0.12  # rad per joint per command
    deadband: float = 0.08  # normalised image error (|x| in [0, 1]) under which the head holds still
    min_interval: float = 0.25  # s between commands
    move_time: float = 0.4  # s, time_from_start of the commanded point
    pan_min: float = -1.24  # rad, head_1_joint limits (Tiago++ URDF: +-1.309; kept inside)
    pan_max: float = 1.24
    tilt_min: float = -0.98  # rad, head_2_joint limits (URDF: -1.047 .. 0.785)
    tilt_max: float = 0.72

    @classmethod
    def from_params(cls, get: Callable[[str, Any], Any], prefix: str = "~head_") -> "HeadConfig":
        return cls(**_read_params(cls, get, prefix))


@dataclass(frozen=True)
class TorsoConfig:
    base: float = 0.15  # m, torso_lift_joint position for neutral/other emotions
    up: float = 0.05  # m added for happy / surprise
    down: float = 0.05  # m removed for sad / fear
    min: float = 0.0  # m, joint limits (Tiago++: 0 .. 0.35)
    max: float = 0.35
    max_step: float = 0.05  # m per command
    hold: float = 1.0  # s a label must persist before the torso reacts
    min_interval: float = 2.0  # s between commands
    move_time: float = 1.5  # s

    @classmethod
    def from_params(cls, get: Callable[[str, Any], Any], prefix: str = "~torso_") -> "TorsoConfig":
        return cls(**_read_params(cls, get, prefix))


def _read_params(cls: Any, get: Callable[[str, Any], Any], prefix: str) -> Dict[str, Any]:
    out = {}
    errors = []
    for f in fields(cls):
        default = f.default
        value = get(prefix + f.name, default)
        try:
            if isinstance(default, bool):
                value = value if isinstance(value, bool) else str(value).lower() in ("1", "true", "yes")
            elif isinstance(default, (int, float, str)):
                value = type(default)(value)
        except (TypeError, ValueError):
            errors.append("{}{} = {!r} is not a {}".format(prefix, f.name, value, type(default).__name__))
        out[f.name] = value
    if errors:
        raise ValueError("bad parameters: " + "; ".join(errors))
    return out


# ---------------------------------------------------------------------- controllers (no ROS needed)
class HeadTracker:
    """Pan/tilt steps that bring a face box to the image centre, bounded per step and by the joint limits."""

    def __init__(self, cfg: Optional[HeadConfig] = None) -> None:
        self.cfg = cfg or HeadConfig()
        self.position = [0.0, 0.0]  # pan, tilt (rad): measured (joint_states) or last commanded
        self._last = -1e9

    def measured(self, pan: float, tilt: float) -> None:
        self.position = [float(pan), float(tilt)]

    def command(self, box: Sequence[float], width: int, height: int, now: float) -> Optional[Tuple[float, float]]:
        """Target (pan, tilt) for a face box in a width x height image, or None (centred / too soon)."""
        c = self.cfg
        if now - self._last < c.min_interval:
            return None
        x, y, w, h = box
        ex = (x + w / 2.0 - width / 2.0) / (width / 2.0)  # +: face right of centre
        ey = (y + h / 2.0 - height / 2.0) / (height / 2.0)  # +: face below centre
        if abs(ex) < c.deadband and abs(ey) < c.deadband:
            return None
        ax = math.atan(ex * math.tan(math.radians(c.hfov) / 2.0))
        ay = math.atan(ey * math.tan(math.radians(c.vfov) / 2.0))
        dpan = max(-c.max_step, min(c.max_step, -c.gain * ax))  # face right -> turn right (pan decreases)
        dtilt = max(-c.max_step, min(c.max_step, -c.gain * ay))  # face low -> look down (tilt decreases)
        if abs(ex) < c.deadband:
            dpan = 0.0
        if abs(ey) < c.deadband:
            dtilt = 0.0
        pan = max(c.pan_min, min(c.pan_max, self.position[0] + dpan))
        tilt = max(c.tilt_min, min(c.tilt_max, self.position[1] + dtilt))
        if abs(pan - self.position[0]) < 1e-4 and abs(tilt - self.position[1]) < 1e-4:
            return None  # at a limit
        self.position = [pan, tilt]
        self._last = now
        return pan, tilt


class TorsoResponder:
    """Torso height that follows the main face's (stable) emotion: up for happy/surprise, down for sad/fear."""

    UP, DOWN = ("happy", "surprise"), ("sad", "fear")

    def __init__(self, cfg: Optional[TorsoConfig] = None) -> None:
        self.cfg = cfg or TorsoConfig()
        self.position = None  # type: Optional[float]  # last commanded height
        self._label = None  # type: Optional[str]
        self._since = 0.0
        self._last = -1e9

    def target_for(self, label: str) -> float:
        c = self.cfg
        t = c.base + (c.up if label in self.UP else -c.down if label in self.DOWN else 0.0)
        return max(c.min, min(c.max, t))

    def update(self, label: Optional[str], now: float) -> Optional[float]:
        """The new torso height to command, or None."""
        c = self.cfg
        if label != self._label:
            self._label, self._since = label, now
            return None
        if label is None or now - self._since < c.hold or now - self._last < c.min_interval:
            return None
        target = self.target_for(label)
        cur = c.base if self.position is None else self.position
        step = max(-c.max_step, min(c.max_step, target - cur))
        if self.position is not None and abs(step) < 1e-4:
            return None
        self.position = max(c.min, min(c.max, cur + step))
        self._last = now
        return self.position


class LatestQueue:
    """Bounded frame queue: put() never blocks and drops the oldest item when full."""

    def __init__(self, maxlen: int = 1) -> None:
        self._items = deque(maxlen=max(1, int(maxlen)))  # type: Deque[Any]
        self._cond = threading.Condition()
        self.dropped = 0

    def put(self, item: Any) -> None:
        with self._cond:
            if len(self._items) == self._items.maxlen:
                self.dropped += 1
            self._items.append(item)
            self._cond.notify()

    def get(self, timeout: float) -> Optional[Any]:
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            return self._items.popleft() if self._items else None


def main_face(faces: Sequence[Any], prefer: Optional[int]) -> Optional[Any]:
    """The face to follow: the previously followed track if still present, else the largest face."""
    if not faces:
        return None
    for f in faces:
        if prefer is not None and f.track_id == prefer:
            return f
    return max(faces, key=lambda f: f.box[2] * f.box[3])


def results_json(res: Any, stamp: float, frame_id: str, main: Optional[Any]) -> Dict[str, Any]:
    d = res.to_json()
    for fd, f in zip(d["faces"], res.faces):
        fd["id"] = f.track_id
    d.update(stamp=stamp, frame_id=frame_id, main=main.track_id if main is not None else None)
    return d


# ---------------------------------------------------------------------- the node
class EmotionNode:
    def __init__(self, cfg: NodeConfig, pipeline: Any, head: HeadTracker, torso: TorsoResponder) -> None:
        import rospy
        from sensor_msgs.msg import Image, JointState
        from std_msgs.msg import String
        from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

        self.rospy = rospy
        self.Image, self.JointState, self.String = Image, JointState, String
        self.JointTrajectory, self.JointTrajectoryPoint = JointTrajectory, JointTrajectoryPoint
        self.cfg, self.pipeline, self.head, self.torso = cfg, pipeline, head, torso
        self.queue = LatestQueue(cfg.queue_size)
        self._last_t = None  # type: Optional[float]
        self.throttled = 0  # frames skipped by ~rate
        self.stop = threading.Event()
        self.processed = self.stale = self.bad = 0
        self._main_id = None  # type: Optional[int]
        self._pubs = {}  # type: Dict[str, Any]
        self._subs = []  # type: List[Any]
        self._worker = None  # type: Optional[threading.Thread]
        self.reregistrations = 0

    # -------------------------------------------------------------- wiring
    def connect(self) -> None:
        rp, c = self.rospy, self.cfg
        self._pubs = {
            "annotated": rp.Publisher(c.annotated_topic, self.Image, queue_size=1),
            "results": rp.Publisher(c.results_topic, self.String, queue_size=5),
            "head": rp.Publisher(c.head_topic, self.JointTrajectory, queue_size=1),
            "torso": rp.Publisher(c.torso_topic, self.JointTrajectory, queue_size=1),
        }
        self._subs = [rp.Subscriber(c.image_topic, self.Image, self._on_image, queue_size=1, buff_size=1 << 24)]
        if c.head_enabled and c.joint_states_topic:
            self._subs.append(rp.Subscriber(c.joint_states_topic, self.JointState, self._on_joint_states,
                                            queue_size=1))

    def start(self) -> None:
        self.connect()
        self._worker = threading.Thread(target=self._work, name="ferry-worker", daemon=True)
        self._worker.start()

    def shutdown(self, timeout: float = 5.0) -> None:
        self.stop.set()
        if self._worker is not None:
            self._worker.join(timeout)

    # -------------------------------------------------------------- callbacks (never block)
    def _on_image(self, msg: Any) -> None:
        self.queue.put((time.monotonic(), msg))

    def _on_joint_states(self, msg: Any) -> None:
        try:
            pos = dict(zip(msg.name, msg.position))
            if HEAD_JOINTS[0] in pos and HEAD_JOINTS[1] in pos:
                self.head.measured(pos[HEAD_JOINTS[0]], pos[HEAD_JOINTS[1]])
        except (TypeError, ValueError):
            pass

    # -------------------------------------------------------------- processing
    def _age(self, received: float, msg: Any) -> float:
        stamp = msg.header.stamp
        if stamp.secs == 0 and stamp.nsecs == 0:
            return time.monotonic() - received
        return (self.rospy.Time.now() - stamp).to_sec()

    def _trajectory(self, joints: Sequence[str], positions: Sequence[float], move_time: float) -> Any:
        m = self.JointTrajectory()
        m.joint_names = list(joints)
        p = self.JointTrajectoryPoint()
        p.positions = [float(v) for v in positions]
        p.time_from_start = self.rospy.Duration.from_sec(move_time)
        m.points = [p]
        return m

    def handle(self, msg: Any, received: float) -> bool:
        """Process one image message; False when it was dropped (stale or bad)."""
        from ferry_robot.pipeline import BadFrame
        from ferry_robot.rosimg import BadImage, bgr_to_image, image_to_bgr

        if self.cfg.rate > 0 and self._last_t is not None and received - self._last_t < 1.0 / self.cfg.rate:
            self.throttled += 1
            return False
        age = self._age(received, msg)
        if age > self.cfg.max_age:
            self.stale += 1
            self.rospy.logdebug("ferry: dropped a frame {:.2f} s old (max_age {:.2f} s)".format(age, self.cfg.max_age))
            return False
        try:
            frame = image_to_bgr(msg)
            render = self._pubs["annotated"].get_num_connections() > 0
            res = self.pipeline.process(frame, index=self.processed, render=render)
        except (BadImage, BadFrame) as e:
            self.bad += 1
            self.rospy.logwarn_throttle(5.0, "ferry: skipped a bad image on {}: {} ({} so far)".format(
                self.cfg.image_topic, e, self.bad))
            return False
        self.processed += 1
        self._last_t = received
        main = main_face(res.faces, self._main_id)
        self._main_id = main.track_id if main is not None else None
        stamp = msg.header.stamp.to_sec()
        self._pubs["results"].publish(self.String(data=json.dumps(
            results_json(res, stamp, msg.header.frame_id, main))))
        if res.annotated is not None:
            self._pubs["annotated"].publish(bgr_to_image(res.annotated, self.Image, msg.header))
        now = time.monotonic()
        if self.cfg.head_enabled and main is not None:
            target = self.head.command(main.box, frame.shape[1], frame.shape[0], now)
            if target is not None:
                self._pubs["head"].publish(self._trajectory(HEAD_JOINTS, target, self.head.cfg.move_time))
        if self.cfg.torso_enabled:
            height = self.torso.update(main.label if main is not None else None, now)
            if height is not None:
                self._pubs["torso"].publish(self._trajectory([TORSO_JOINT], [height], self.torso.cfg.move_time))
        return True

    def _work(self) -> None:
        rp = self.rospy
        while not self.stop.is_set() and not rp.is_shutdown():
            item = self.queue.get(timeout=0.1)
            if item is None:
                continue
            received, msg = item
            try:
                self.handle(msg, received)
            except Exception:  # keep the robot's node alive; the traceback goes to the log
                if self.stop.is_set() or rp.is_shutdown():
                    break
                rp.logerr("ferry: frame processing failed:\n{}".format(traceback.format_exc()))

    # -------------------------------------------------------------- master restarts
    def check_master(self) -> str:
        """'ok', 'down', or 'reregistered' (the master did not know this node: it restarted)."""
        import rosgraph

        name = self.rospy.get_name()
        try:
            rosgraph.Master(name).lookupNode(name)
            return "ok"
        except rosgraph.MasterError:
            pass  # reachable, but this node is unknown: a fresh master
        except Exception:  # socket errors: master down
            return "down"
        self.reregister()
        return "reregistered"

    def reregister(self) -> None:
        """Register every publication, subscription and service with the (new) master, as rospy does at start."""
        import rosgraph
        from rospy.core import xmlrpcapi
        from rospy.impl import registration

        rp = self.rospy
        name, uri = rp.get_name(), rp.get_node_uri()
        master = xmlrpcapi(rosgraph.get_master_uri(), cache=False)
        tm, sm = registration.get_topic_manager(), registration.get_service_manager()
        reg_man = next((lst for lst in registration.get_registration_listeners().listeners
                        if isinstance(lst, registration.RegManager)), None)
        failed = []
        for topic, dtype in tm.get_publications():
            if master.registerPublisher(name, topic, dtype, uri)[0] != 1:
                failed.append(topic)
        for topic, dtype in tm.get_subscriptions():
            code, _msg, pubs = master.registerSubscriber(name, topic, dtype, uri)
            if code != 1:
                failed.append(topic)
            elif reg_man is not None:
                reg_man.publisher_update(topic, pubs)  # connect to publishers that are already back
        for service, service_uri in sm.get_services():
            if master.registerService(name, service, service_uri, uri)[0] != 1:
                failed.append(service)
        if failed:
            rp.logwarn("ferry: the new master refused {}".format(", ".join(failed)))
        self.reregistrations += 1
        rp.loginfo("ferry: master restarted; registered {} publications, {} subscriptions, {} services again".format(
            len(tm.get_publications()), len(tm.get_subscriptions()), len(sm.get_services())))


# ---------------------------------------------------------------------- entry point
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ferry-robot-node", description=__doc__.split("\n")[0],
                                epilog="Other settings are private ROS parameters (_name:=value); see the module doc.")
    p.add_argument("--model", metavar="BUNDLE_DIR", help="release bundle (overrides ~model)")
    return p


def main(argv: Optional[List[str]] = None) -> int:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    stop = threading.Event()

    def _deferred(signum: int, _frame: Any) -> None:  # only sets a flag: safe at any point of rospy's startup
        stop.set()

    signal.signal(signal.SIGINT, _deferred)
    signal.signal(signal.SIGTERM, _deferred)
    try:
        import rospy
    except ImportError as e:
        log.error("rospy is not importable (%s): install ROS Noetic / Debian's python3-rospy", e)
        return 2

    def _relay() -> None:  # turns the flag into a rospy shutdown, outside signal context
        stop.wait()
        rospy.signal_shutdown("signal")

    threading.Thread(target=_relay, name="ferry-signal-relay", daemon=True).start()
    argv = list(sys.argv if argv is None else argv)
    args = build_parser().parse_args(rospy.myargv(argv)[1:])
    import rosgraph

    waited = 0.0
    while not rosgraph.is_master_online():  # init_node would fail setting ~params on an absent master
        if waited == 0.0:
            log.info("ferry: waiting for the ROS master at %s", rosgraph.get_master_uri())
        if stop.wait(0.5):
            log.info("ferry: stopped before the master came up")
            return 0
        waited += 0.5
    try:
        rospy.init_node("ferry_emotion", argv=argv, disable_signals=True)
    except rospy.exceptions.ROSInitException as e:
        log.info("ferry: shut down before the node was registered (%s)", e)
        return 0
    if stop.is_set():
        return 0
    # rospy's logging.config.fileConfig disabled every logger created before init_node and sends the rest to its
    # log file (ROS_LOG_DIR); the node itself reports through rospy.log* (console + /rosout)
    for name, lg in list(logging.Logger.manager.loggerDict.items()):
        if name.startswith("ferry_robot") and isinstance(lg, logging.Logger):
            lg.disabled = False

    from ferry_robot.bundle import BundleError, load_bundle
    from ferry_robot.bundlepath import default_bundle
    from ferry_robot.pipeline import Pipeline, detect_config

    try:
        cfg = NodeConfig.from_params(rospy.get_param)
        head, torso = HeadTracker(HeadConfig.from_params(rospy.get_param)), TorsoResponder(
            TorsoConfig.from_params(rospy.get_param))
        bundle = load_bundle(args.model or cfg.model or default_bundle())
        overrides = {"every": cfg.detect_every}  # type: Dict[str, Any]
        if cfg.detect_width >= 0:
            overrides["detect_width"] = cfg.detect_width
        pipeline = Pipeline.from_bundle(bundle, threads=cfg.threads, crop=bundle.crop_policy(align=cfg.align),
                                        detect=detect_config(bundle, cfg.detector, **overrides))
    except (ValueError, BundleError) as e:  # ClassifierError, DetectorError are ValueErrors too
        rospy.logfatal("ferry: {}".format(e))
        rospy.signal_shutdown("bad configuration")
        return 2
    node = EmotionNode(cfg, pipeline, head, torso)
    node.start()
    rospy.loginfo("ferry: {} ({} detector, align {}) on {} -> {}, {}, {}, {}".format(
        bundle.name, pipeline.detector.name, "on" if cfg.align else "off", cfg.image_topic, cfg.annotated_topic,
        cfg.results_topic, cfg.head_topic, cfg.torso_topic))
    state = "ok"
    while not stop.wait(cfg.master_check) and not rospy.is_shutdown():
        try:
            new = node.check_master()
        except Exception as e:  # a half-started master: try again next tick
            rospy.logwarn("ferry: master check failed: {}".format(e))
            continue
        if new != state:
            rospy.loginfo("ferry: master {}".format(new))
            state = "ok" if new == "reregistered" else new
    node.shutdown()
    if not rospy.is_shutdown():
        rospy.signal_shutdown("ferry node stopping")
    rospy.loginfo("ferry: stopped after {} frames ({} stale, {} bad, {} dropped in the queue, {} re-registrations)"
                  .format(node.processed, node.stale, node.bad, node.queue.dropped, node.reregistrations))
    return 0


if __name__ == "__main__":
    sys.exit(main())
