"""Named QoS profiles of the project (STYLE.md §9: QoS profiles are named constants).

They live in msg_codec, the package both sides of the link and the replay share (ARCHITECTURE.md §2), so the
nodes need not import replay; this is the one msg_codec module that imports rclpy (rclpy.qos only).

Replay publishers are RELIABLE: a RELIABLE writer matches both RELIABLE and BEST_EFFORT readers, and with
the big-SHM Fast DDS profile it delivered every 6 MB frame at 10-30 Hz (spec/ros2_from_pypi.md §3).
Node inputs are RELIABLE too, so a lock-step replay (ARCHITECTURE.md §1: online AP == offline AP) never
loses a frame to a full history. Tools that listen to someone else's topic (record, topic hz/bw/echo)
copy the publishers' reliability and durability instead (`matching_subscription_qos`), as rosbag2 does.
"""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

def reliable(depth: int = 10, latched: bool = False) -> QoSProfile:
    """RELIABLE, keep the last `depth`, VOLATILE (or TRANSIENT_LOCAL if latched): every named profile below."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


REPLAY_PUB = reliable()     # /vehicle/*, /infrastructure/camera/*, /ground_truth/boxes as `emiff replay` publishes them
SENSOR_SUB = reliable()     # camera, camera_info and pose subscriptions of the two nodes
FEATURE = reliable(latched=True)  # /infrastructure/emiff/feature: small frames, every one counts for the fused
# result; TRANSIENT_LOCAL on both ends, so a vehicle node that matches the infrastructure node late (discovery
# under load, a restart) still gets the last 10 features, and its pairing takes the one within max_age_ms
DETECTIONS = reliable()     # /vehicle/emiff/detections: one array per vehicle frame; replay --lock-step waits on it
DIAGNOSTICS = reliable()    # /diagnostics
CLOCK = reliable(depth=1)   # /clock: rclpy's TimeSource reads BEST_EFFORT depth 1; a RELIABLE writer matches it


def matching_subscription_qos(publisher_qos: list[QoSProfile], depth: int = 100) -> QoSProfile:
    """A reader QoS that matches every given writer: RELIABLE only if all writers are RELIABLE,
    TRANSIENT_LOCAL only if all are (a RELIABLE reader does not match a BEST_EFFORT writer)."""
    reliable = bool(publisher_qos) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in publisher_qos)
    latched = bool(publisher_qos) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in publisher_qos)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
