"""Named QoS profiles of the project, and the rosbag2 text form of an offered QoS (docs/nodes.md, "QoS").

They live in ros_runtime, which both sides of the link and the replay share, so the nodes need not
import replay (rclpy.qos only).

- Sensor inputs of the nodes (images, camera_info, poses): BEST_EFFORT readers by default, because a
  BEST_EFFORT reader matches both RELIABLE publishers (`emiff replay`, `ros2 bag play`) and BEST_EFFORT
  ones (camera drivers and localization use the sensor-data profile); a RELIABLE reader would not match the
  latter. `sensor_qos:=reliable` asks for RELIABLE (lock-step replays that must lose nothing).
- The feature topic crosses the radio link: RELIABLE and TRANSIENT_LOCAL on both ends, the writer KEEP_LAST 1
  (the reader keeps 10). Why in docs/nodes.md and docs/link.md: a feature is ~24 UDP fragments, and RELIABLE
  repairs a lost fragment instead of losing the frame; a writer history of 1 means a congested link carries
  only the newest feature, never repairs of stale ones (the writer never blocks); TRANSIENT_LOCAL hands a
  vehicle that comes into range the latest feature at once.
- Replay publishers are RELIABLE (a RELIABLE writer matches both kinds of reader) unless the recording says
  what the original publisher offered (`offered_qos_profiles`, below), which `emiff replay` then reuses.
"""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ros_runtime.errors import RosRuntimeError
from ros_runtime.params import Param


def reliable(depth: int = 10, latched: bool = False) -> QoSProfile:
    """RELIABLE, keep the last `depth`, VOLATILE (or TRANSIENT_LOCAL if latched)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def best_effort(depth: int = 10) -> QoSProfile:
    """BEST_EFFORT, keep the last `depth`, VOLATILE: matches RELIABLE and BEST_EFFORT writers."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


REPLAY_PUB = reliable()     # what `emiff replay` offers when a recording stores no QoS; `emiff convert` stores it
SENSOR_QOS = {"best_effort": best_effort(), "reliable": reliable()}   # the nodes' `sensor_qos` parameter
SENSOR_SUB = SENSOR_QOS["best_effort"]
SENSOR_QOS_PARAM = Param("sensor_qos", "best_effort", "camera and pose subscriptions: best_effort matches every "
                         "publisher", choices=tuple(SENSOR_QOS))   # both nodes' parameter
SENSOR_DATA = best_effort(depth=5)  # rclpy's qos_profile_sensor_data, as camera drivers publish
FEATURE = reliable(latched=True)    # /infrastructure/emiff/feature: the vehicle node's reader (docs/nodes.md)
FEATURE_PUB = reliable(depth=1, latched=True)   # the infrastructure node's writer: only the newest feature is
# worth the link (docs/link.md: at 27 Mbit/s with emiff_b's 491 kB feature depth 1 fused 70 % of frames, depth 10 30 %)
DETECTIONS = reliable()     # /vehicle/emiff/detections: one array per vehicle frame; replay --lock-step waits on it
DIAGNOSTICS = reliable()    # /diagnostics
TF = reliable(depth=100)    # /tf as `emiff replay` republishes it on a full ROS install
TF_STATIC = reliable(depth=1, latched=True)   # /tf_static as tf2's static broadcaster offers it
CLOCK = reliable(depth=1)   # /clock: rclpy's TimeSource reads BEST_EFFORT depth 1; a RELIABLE writer matches it


def matching_subscription_qos(publisher_qos: list[QoSProfile], depth: int = 100) -> QoSProfile:
    """A reader QoS that matches every given writer: RELIABLE only if all writers are RELIABLE,
    TRANSIENT_LOCAL only if all are (a RELIABLE reader does not match a BEST_EFFORT writer)."""
    reliable_all = bool(publisher_qos) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in publisher_qos)
    latched = bool(publisher_qos) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in publisher_qos)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE if reliable_all else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def replay_qos(offered: list[QoSProfile], fallback: QoSProfile = REPLAY_PUB) -> QoSProfile:
    """The writer QoS a replay uses for recorded publishers' profiles: one that every reader of any of them
    would match (RELIABLE if any was, TRANSIENT_LOCAL if any was), depth the largest; `fallback` if none."""
    if not offered:
        return fallback
    rel = any(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    latched = any(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(max(int(q.depth) for q in offered), 1),
                      reliability=ReliabilityPolicy.RELIABLE if rel else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


# ---- rosbag2's `offered_qos_profiles` (MCAP channel metadata) -------------------------------------------------------
OFFERED_QOS_KEY = "offered_qos_profiles"
_INFINITE = (9223372036, 854775807)            # rmw's "infinite" duration as rosbag2 writes it
_HISTORY = {HistoryPolicy.KEEP_LAST: "keep_last", HistoryPolicy.KEEP_ALL: "keep_all",
            HistoryPolicy.SYSTEM_DEFAULT: "system_default"}
_RELIABILITY = {ReliabilityPolicy.RELIABLE: "reliable", ReliabilityPolicy.BEST_EFFORT: "best_effort",
                ReliabilityPolicy.SYSTEM_DEFAULT: "system_default"}
_DURABILITY = {DurabilityPolicy.VOLATILE: "volatile", DurabilityPolicy.TRANSIENT_LOCAL: "transient_local",
               DurabilityPolicy.SYSTEM_DEFAULT: "system_default"}
# Humble-era files write the rmw enum numbers instead of names
_NUMBERS = {"history": {"0": "system_default", "1": "keep_last", "2": "keep_all", "3": "unknown"},
            "reliability": {"0": "system_default", "1": "reliable", "2": "best_effort", "3": "unknown"},
            "durability": {"0": "system_default", "1": "transient_local", "2": "volatile", "3": "unknown"}}


class QosTextError(RosRuntimeError):
    """An `offered_qos_profiles` text that is not rosbag2's YAML list form; names the line."""


def _duration(name: str) -> list[str]:
    return [f"  {name}:", f"    sec: {_INFINITE[0]}", f"    nsec: {_INFINITE[1]}"]


def offered_qos_text(profiles: list[QoSProfile]) -> str:
    """Profiles -> rosbag2's (Jazzy) YAML text: a list of mappings, policies by name, infinite durations."""
    lines: list[str] = []
    for q in profiles:
        lines += [f"- history: {_HISTORY.get(q.history, 'unknown')}", f"  depth: {int(q.depth)}",
                  f"  reliability: {_RELIABILITY.get(q.reliability, 'unknown')}",
                  f"  durability: {_DURABILITY.get(q.durability, 'unknown')}", *_duration("deadline"),
                  *_duration("lifespan"), "  liveliness: automatic", *_duration("liveliness_lease_duration"),
                  "  avoid_ros_namespace_conventions: false"]
    return "\n".join(lines) if lines else "[]"


def _profile(fields: dict[str, str], where: str) -> QoSProfile:
    def policy(name: str, table: dict) -> object:
        value = _NUMBERS[name].get(fields.get(name, "unknown"), fields.get(name, "unknown"))
        by_name = {v: k for k, v in table.items()}
        if value not in by_name and value != "unknown":
            raise QosTextError(f"{where}: {name} {fields[name]!r}: expected one of {', '.join(by_name)}")
        return by_name.get(value, list(table)[-1])   # unknown -> system default
    try:
        depth = int(fields.get("depth", "0"))
    except ValueError:
        raise QosTextError(f"{where}: depth {fields['depth']!r}: expected an integer") from None
    history = policy("history", _HISTORY)
    if history != HistoryPolicy.KEEP_ALL and depth < 1:
        history, depth = HistoryPolicy.KEEP_LAST, 10   # rosbag2 records "unknown, depth 0" for some writers
    return QoSProfile(history=history, depth=max(depth, 1), reliability=policy("reliability", _RELIABILITY),
                      durability=policy("durability", _DURABILITY))


def parse_offered_qos(text: str, where: str = "offered_qos_profiles") -> list[QoSProfile]:
    """rosbag2's YAML list (Jazzy names or Humble numbers) -> profiles. Only the top-level scalar keys
    matter (history, depth, reliability, durability); nested durations are skipped."""
    text = text.strip().strip('"').replace("\\n", "\n")
    if text in ("", "[]"):
        return []
    items: list[dict[str, str]] = []
    for n, raw in enumerate(text.splitlines(), 1):
        if not raw.strip() or raw.startswith("    "):
            continue
        if raw.startswith("- "):
            items.append({})
            raw = "  " + raw[2:]
        key, sep, value = raw.strip().partition(":")
        if not items or not sep or not raw.startswith("  "):
            raise QosTextError(f"{where} line {n} {raw!r}: expected '- key: value' items, as rosbag2 writes them")
        items[-1][key.strip()] = value.strip()
    return [_profile(fields, f"{where} item {i}") for i, fields in enumerate(items)]


def describe(q: QoSProfile) -> str:
    """'reliable/transient_local depth 10' for log lines."""
    return f"{_RELIABILITY.get(q.reliability, '?')}/{_DURABILITY.get(q.durability, '?')} depth {q.depth}"
