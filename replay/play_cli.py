"""`emiff replay IN.mcap [options]`: the command line of replay/player.py (options, checks, one run).

Bad options and unreadable files are one line on stderr and exit code 2; SIGINT/SIGTERM end the replay
cleanly with exit code 0 after the summary.
"""
from __future__ import annotations

import argparse
import sys
import threading

from replay.convert import VEHICLE_POSE
from replay.mcap_io import McapIOError, msg_class
from replay.player import DEFAULT_LOCK_TYPE, QOS_CHOICES, Player, PlayOptions


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="emiff replay", description="publish an MCAP's topics as live ROS 2 topics, with the recorded timing")
    p.add_argument("mcap", help="input .mcap (from emiff convert or emiff record)")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1.0)")
    p.add_argument("--loop", action="store_true", help="start again at the end")
    p.add_argument("--start", type=float, default=0.0, help="skip the first SEC seconds of log time")
    p.add_argument("--limit", type=int, default=None, help="stop after N vehicle frames (pairs), all passes counted")
    p.add_argument("--clock", action="store_true", help="publish /clock (rosgraph_msgs/Clock) with the log time")
    p.add_argument("--lock-step", default=None, metavar="TOPIC", help="after each vehicle image wait for TOPIC")
    p.add_argument("--lock-type", default=DEFAULT_LOCK_TYPE, help=f"type of the lock-step topic ({DEFAULT_LOCK_TYPE})")
    p.add_argument("--lock-timeout", type=float, default=5.0, help="seconds to wait per frame (default 5)")
    p.add_argument("--wait-subscribers", type=float, default=5.0,
                   help="seconds to wait for a matched reader on every topic before starting (default 5)")
    p.add_argument("--readers", action="append", default=[], metavar="TOPIC=N",
                   help="wait for N matched readers on TOPIC before starting, not 1 (repeatable)")
    p.add_argument("--topics", nargs="+", default=None, help="only these topics")
    p.add_argument("--restamp", action="store_true", help="header.stamp := publish wall time (latency benchmarks)")
    p.add_argument("--qos", action="append", default=[], metavar="[TOPIC=]PROFILE",
                   help=f"publisher QoS instead of the recorded one: {', '.join(QOS_CHOICES)} (repeatable; "
                        "without TOPIC= for every topic)")
    p.add_argument("--namespace", default="", help="publish every topic under this namespace, e.g. /rsu7")
    p.add_argument("--pose-rate", type=float, default=None, metavar="HZ",
                   help=f"replace {VEHICLE_POSE} by poses resampled at HZ (a localization stream)")
    p.add_argument("--pose-offset-ms", type=float, default=0.0,
                   help="with --pose-rate: the resampled stamps start this far after each scene's first image")
    p.add_argument("--start-at", type=int, default=None, metavar="WALL_NS",
                   help="send the first message at this time.time_ns() (two replays in step, e.g. one per host)")
    p.add_argument("--shift-stamps", action="store_true",
                   help="with --start-at: header.stamp += WALL_NS - first log time (wall-clock stamps, frames intact)")
    return p


def _options(a: argparse.Namespace) -> PlayOptions:
    for name, value, ok in (("--rate", a.rate, 1e-6 <= a.rate <= 1e9), ("--start", a.start, 0 <= a.start <= 1e9),
                            ("--limit", a.limit, a.limit is None or a.limit > 0),
                            ("--lock-timeout", a.lock_timeout, a.lock_timeout > 0),
                            ("--wait-subscribers", a.wait_subscribers, a.wait_subscribers >= 0),
                            ("--start-at", a.start_at, a.start_at is None or a.start_at > 0)):
        if not ok:
            raise ValueError(f"{name} {value}: expected a positive number (--rate in [1e-6, 1e9], --start at most 1e9 s)")
    if a.shift_stamps and (a.start_at is None or a.restamp):
        raise ValueError("--shift-stamps needs --start-at WALL_NS and excludes --restamp")
    if a.pose_rate is not None and (a.pose_rate <= 0 or a.restamp):
        raise ValueError(f"--pose-rate {a.pose_rate}: expected a positive rate in Hz, and no --restamp with it")
    if a.namespace and not re_namespace(a.namespace):
        raise ValueError(f"--namespace {a.namespace!r}: expected an absolute ROS namespace such as /rsu7")
    return PlayOptions(rate=a.rate, loop=a.loop, start_s=a.start, limit=a.limit, clock=a.clock,
                       lock_step=a.lock_step, lock_type=a.lock_type, lock_timeout_s=a.lock_timeout,
                       wait_subscribers_s=a.wait_subscribers, topics=a.topics, restamp=a.restamp,
                       min_readers=parse_readers(a.readers), qos=parse_qos(a.qos), namespace=a.namespace.rstrip("/"),
                       pose_rate_hz=a.pose_rate, pose_offset_ms=a.pose_offset_ms, start_at_ns=a.start_at,
                       shift_stamps=a.shift_stamps)


def re_namespace(ns: str) -> bool:
    import re
    return re.fullmatch(r"(/[A-Za-z][A-Za-z0-9_]*)+/?", ns) is not None


def parse_qos(items: list[str]) -> dict[str, str]:
    """['best_effort', '/a=reliable'] -> {'': 'best_effort', '/a': 'reliable'}; a bad item -> ValueError."""
    out: dict[str, str] = {}
    for item in items:
        topic, _, profile = item.rpartition("=")
        if profile not in QOS_CHOICES or (topic and not topic.startswith("/")):
            raise ValueError(f"--qos {item!r}: expected [TOPIC=]PROFILE with PROFILE one of {', '.join(QOS_CHOICES)}")
        out[topic] = profile
    return out


def parse_readers(items: list[str]) -> dict[str, int]:
    """['/a=2', '/b=3'] -> {'/a': 2, '/b': 3}; a malformed item -> ValueError naming it."""
    out: dict[str, int] = {}
    for item in items:
        topic, sep, n = item.rpartition("=")
        if not sep or not topic.startswith("/") or not n.isdigit() or int(n) < 1:
            raise ValueError(f"--readers {item!r}: expected TOPIC=N, e.g. /vehicle/camera/image/compressed=2")
        out[topic] = int(n)
    return out


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    try:
        opts = _options(a)
        if opts.lock_step:
            msg_class(opts.lock_type)
    except (ValueError, McapIOError) as e:
        print(f"emiff replay: {e}", file=sys.stderr)
        return 2
    from msg_codec.ros_env import init_tool
    stop = init_tool()  # SIGINT/SIGTERM set `stop`: exit 0
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    node = rclpy.create_node("emiff_replay")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    try:
        player = Player(node, a.mcap, opts, stop)
        spinner.start()
        stats = player.run()
        player.flush()
    except McapIOError as e:
        print(f"emiff replay: {e}", file=sys.stderr)
        return 2
    finally:
        executor.shutdown()
        if spinner.is_alive():
            spinner.join(timeout=5)  # a spinning thread alive at interpreter exit aborts the process
        node.destroy_node()
        rclpy.try_shutdown()
    for topic, n in sorted(stats.published.items()):
        print(f"  {topic:<42} {n:>7}")
    print(stats.line(), flush=True)
    return 0
