"""Test helper processes (run as `python tests/replay/probe.py MODE ...` with the ros_domain env).

  sub      subscribe (raw) to TOPIC=TYPE pairs and write one JSON line per message:
           {"topic", "stamp_ns", "size", "sha256", "recv_ns"}; ends after --expect messages or --timeout
  respond  answer each vehicle image with a MarkerArray on /vehicle/emiff/detections carrying its stamp
           (after --delay s) and log {"answered", "recv_ns", "answered_at_ns"} per image
  pub      publish known messages forever (until SIGINT/--timeout): CompressedImages of cycling sizes on
           /probe/image and a fixed box MarkerArray on /probe/boxes; writes the expected values to --out
"""
from __future__ import annotations

import argparse
import hashlib
import json
import signal
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from ros_runtime.ros_env import use_shm_profile  # noqa: E402

# Sizes chosen so that lengths are not multiples of 4 (CDR padding) and cover small to 1 MB.
PUB_DATA_SIZES = [1, 7, 1000, 4099, 65537, 1_000_003]
PUB_FRAME_IDS = ["", "a", "cam", "cam_", "vehicle_camera"]
PUB_BOXES = [[10.5, -2.25, -0.8, 4.2, 1.8, 1.5, 0.3], [35.125, 7.5, -1.0, 12.0, 2.5, 3.2, -2.0],
             [60.0, 0.0, 0.2, 4.5, 1.9, 1.6, 3.0]]
PUB_SCORES = [0.9, 0.55, 0.125]


def _sub(node, a, stop) -> None:
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message, serialize_message
    from msg_codec.camera import stamp_to_ns
    from replay.mcap_io import message_stamp_ns, msg_class
    out = open(a.out, "w")
    n = [0]
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT if a.best_effort else ReliabilityPolicy.RELIABLE)
    for spec in a.topics:
        topic, type_name = spec.split("=")
        cls = msg_class(type_name)

        def cb(data: bytes, topic=topic, cls=cls) -> None:
            recv = time.time_ns()
            msg = deserialize_message(data, cls)
            # RTPS pads small samples to 4 B: the message's own bytes are the first len(serialize(msg))
            own = data[:len(serialize_message(msg))]
            stamp = stamp_to_ns(msg.clock) if hasattr(msg, "clock") else message_stamp_ns(msg)
            rec = {"topic": topic, "stamp_ns": stamp, "size": len(own),
                   "sha256": hashlib.sha256(own).hexdigest(), "recv_ns": recv}
            out.write(json.dumps(rec) + "\n")
            out.flush()
            n[0] += 1
            if a.expect and n[0] >= a.expect:
                stop.set()
        node.create_subscription(cls, topic, cb, qos, raw=True)
    Path(a.out + ".ready").write_text("ready")


def _respond(node, a, stop) -> None:
    import numpy as np
    from sensor_msgs.msg import CompressedImage
    from visualization_msgs.msg import MarkerArray
    from msg_codec.camera import stamp_to_ns
    from msg_codec.markers import boxes_to_marker_array
    from ros_runtime.qos import DETECTIONS, SENSOR_SUB
    pub = node.create_publisher(MarkerArray, "/vehicle/emiff/detections", DETECTIONS)
    log = open(a.out, "w")

    def cb(msg) -> None:
        recv = time.time_ns()
        stamp = stamp_to_ns(msg.header.stamp)
        time.sleep(a.delay)  # a slow "model": a lock-step replay must wait for it
        answered_at = time.time_ns()
        pub.publish(boxes_to_marker_array(np.zeros((1, 7)) + 1.0, np.ones(1), stamp))
        log.write(json.dumps({"answered": stamp, "recv_ns": recv, "answered_at_ns": answered_at}) + "\n")
        log.flush()
    node.create_subscription(CompressedImage, "/vehicle/camera/image/compressed", cb, SENSOR_SUB)
    Path(a.out + ".ready").write_text("ready")


def pub_image(i: int):
    from sensor_msgs.msg import CompressedImage
    from msg_codec.camera import ns_to_stamp
    m = CompressedImage()
    m.header.stamp = ns_to_stamp(1_000_000_000 + i)
    m.header.frame_id = PUB_FRAME_IDS[i % len(PUB_FRAME_IDS)]
    m.format = "jpeg"
    m.data = bytes([i % 251]) * PUB_DATA_SIZES[i % len(PUB_DATA_SIZES)]
    return m


def _pub(node, a, stop) -> None:
    import numpy as np
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import CompressedImage
    from visualization_msgs.msg import MarkerArray
    from msg_codec.markers import boxes_to_marker_array
    from ros_runtime.qos import DETECTIONS, REPLAY_PUB
    img_pub = node.create_publisher(CompressedImage, "/probe/image", REPLAY_PUB)
    box_pub = node.create_publisher(MarkerArray, "/probe/boxes", DETECTIONS)
    boxes = boxes_to_marker_array(np.array(PUB_BOXES), np.array(PUB_SCORES), 42_000_000_123)
    cycle = len(PUB_DATA_SIZES) * len(PUB_FRAME_IDS)
    expected = [len(serialize_message(pub_image(i))) for i in range(cycle)]
    tmp = Path(a.out + ".tmp")
    tmp.write_text(json.dumps({"sizes": expected, "rate_hz": a.rate}))
    tmp.rename(a.out)  # the test polls for the file: it must appear complete
    i = [0]

    def tick() -> None:
        img_pub.publish(pub_image(i[0] % cycle))
        box_pub.publish(boxes)
        i[0] += 1
    node.create_timer(1.0 / a.rate, tick)


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("mode", choices=["sub", "respond", "pub"])
    p.add_argument("--topics", nargs="*", default=[])
    p.add_argument("--out", required=True)
    p.add_argument("--expect", type=int, default=0)
    p.add_argument("--timeout", type=float, default=60.0)
    p.add_argument("--rate", type=float, default=20.0)
    p.add_argument("--best-effort", action="store_true")
    p.add_argument("--delay", type=float, default=0.0, help="respond: seconds before answering")
    a = p.parse_args()
    use_shm_profile()
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    rclpy.init(args=[], signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(f"probe_{a.mode}")
    {"sub": _sub, "respond": _respond, "pub": _pub}[a.mode](node, a, stop)
    t_end = time.monotonic() + a.timeout
    try:
        while not stop.is_set() and time.monotonic() < t_end:
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
