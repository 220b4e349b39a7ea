"""`emiff topic list|hz|bw|echo`: the command line of replay/topic_tools.py (options, checks, one run)."""
from __future__ import annotations

import argparse
import sys

from replay.mcap_io import McapIOError
from replay.topic_tools import Bw, Echo, Hz, list_topics


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="emiff topic", description="small equivalents of `ros2 topic`: list, hz, bw, echo")
    sub = p.add_subparsers(dest="cmd", required=True)
    ls = sub.add_parser("list", help="topic names and types")
    # A new participant here sees the others only after up to ~3 s (Fast DDS answers at its periodic
    # participant announcement; measured 0.02-3.1 s with and without the SHM profile), hence 3.5 s.
    ls.add_argument("--wait", type=float, default=3.5, help="seconds of discovery before listing (default 3.5)")
    for name, text in (("hz", "receive rate"), ("bw", "exact bytes per message"), ("echo", "print messages")):
        s = sub.add_parser(name, help=text)
        s.add_argument("topic")
        s.add_argument("--count", type=int, default=None, help="stop after N messages")
        s.add_argument("--duration", type=float, default=None, help="stop after S seconds")
        s.add_argument("--discover-timeout", type=float, default=10.0, help="seconds to wait for the topic")
        if name == "hz":
            s.add_argument("--window", type=int, default=100, help="deltas in the statistics window (default 100)")
        if name == "bw":
            s.add_argument("--each", action="store_true", help="print the size of every message")
    return p


def _make_tool(a: argparse.Namespace, node):
    common = (node, a.topic, a.count, a.duration, a.discover_timeout)
    if a.cmd == "hz":
        return Hz(*common, raw=True, window=a.window)
    if a.cmd == "bw":
        return Bw(*common, raw=True, each=a.each)
    return Echo(*common, raw=False)


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    for name in ("count", "duration", "window"):
        v = getattr(a, name, None)
        if v is not None and v <= 0:
            print(f"emiff topic {a.cmd}: --{name} {v}: expected a positive number", file=sys.stderr)
            return 2
    from ros_runtime.ros_env import init_tool
    stop = init_tool()
    import rclpy

    from replay.record import RecordError
    node = rclpy.create_node("emiff_topic")
    try:
        if a.cmd == "list":
            list_topics(node, a.wait)
            return 0
        tool = _make_tool(a, node)
        tool.spin(stop)
        print(tool.summary(), flush=True)
        return 0
    except (RecordError, McapIOError) as e:
        print(f"emiff topic {a.cmd}: {e}", file=sys.stderr)
        return 2
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
