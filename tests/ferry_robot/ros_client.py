"""Test peer of the ferry ROS node (run as a separate process by tests/ferry_robot/test_ros_node.py).

Publishes an image (rgb8, as the Xtion does) on the camera topic until it has seen, from the node, an annotated
image on /imagesBack, a results String and (with --want-head) a head command; prints one JSON summary on stdout.
--bad first publishes images the node must skip (unsupported encoding, truncated data).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import cv2
import numpy as np
import rospy
from sensor_msgs.msg import Image
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--image", required=True)
    p.add_argument("--timeout", type=float, default=20.0)
    p.add_argument("--want-head", action="store_true")
    p.add_argument("--bad", action="store_true")
    args = p.parse_args(rospy.myargv(sys.argv)[1:])
    bgr = cv2.imread(args.image)
    rospy.init_node("ferry_test_client", anonymous=True, disable_signals=True)
    got = {}

    def keep(key):
        def cb(msg):
            got.setdefault(key, msg)
        return cb

    subs = [rospy.Subscriber("/imagesBack", Image, keep("annotated")),
            rospy.Subscriber("/ferry/emotions", String, keep("results")),
            rospy.Subscriber("/head_controller/command", JointTrajectory, keep("head"))]
    pub = rospy.Publisher("/xtion/rgb/image_raw", Image, queue_size=1)
    h, w = bgr.shape[:2]

    def image(encoding: str, data: bytes, step: int) -> Image:
        m = Image(height=h, width=w, encoding=encoding, step=step, data=data)
        m.header.stamp = rospy.Time.now()
        m.header.frame_id = "xtion_rgb_optical_frame"
        return m

    rgb = np.ascontiguousarray(bgr[:, :, ::-1])
    t0 = time.time()
    while not pub.get_num_connections() and time.time() - t0 < args.timeout:
        time.sleep(0.05)
    if args.bad:
        for _ in range(3):
            pub.publish(image("yuv422", rgb.tobytes(), w * 3))
            time.sleep(0.15)
            pub.publish(image("rgb8", rgb.tobytes()[:1000], w * 3))
            time.sleep(0.15)
    want = {"annotated", "results"} | ({"head"} if args.want_head else set())
    while not want <= set(got) and time.time() - t0 < args.timeout:
        pub.publish(image("rgb8", rgb.tobytes(), w * 3))
        time.sleep(0.1)
    out = {"seconds": round(time.time() - t0, 2), "missing": sorted(want - set(got))}
    if "annotated" in got:
        a = got["annotated"]
        arr = np.frombuffer(a.data, np.uint8).reshape(a.height, a.width, 3)
        out["annotated"] = {"encoding": a.encoding, "shape": list(arr.shape), "frame_id": a.header.frame_id,
                            "changed_pixels": int((np.abs(arr.astype(int) - bgr).sum(2) > 0).sum())}
    if "results" in got:
        out["results"] = json.loads(got["results"].data)
    if "head" in got:
        out["head"] = {"joints": list(got["head"].joint_names), "positions": list(got["head"].points[0].positions),
                       "time_from_start": got["head"].points[0].time_from_start.to_sec()}
    for s in subs:
        s.unregister()
    sys.stdout.write(json.dumps(out) + "\n")
    sys.stdout.flush()
    rospy.signal_shutdown("done")
    return 0 if not out["missing"] else 1


if __name__ == "__main__":
    sys.exit(main())
