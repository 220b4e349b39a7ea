"""`emiff record TOPIC... -o OUT.mcap`: the command line of replay/record.py (options, checks, one run).

Bad options, an unusable output path, a topic never seen: one line on stderr and exit code 2; Ctrl-C/SIGTERM
finalise the file and exit 0.
"""
from __future__ import annotations

import argparse
import sys

from replay.mcap_io import McapIOError
from replay.record import RecordError, record


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="emiff record", description="record topics to an MCAP")
    p.add_argument("topics", nargs="+", help="topics to record")
    p.add_argument("-o", "--output", required=True, help="output .mcap")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    p.add_argument("--count", type=int, default=None, help="stop after N messages (on --count-topic, else on each)")
    p.add_argument("--count-topic", default=None, help="the topic --count counts")
    p.add_argument("--discover-timeout", type=float, default=10.0, help="seconds to wait for each topic (default 10)")
    return p


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    if a.count_topic is not None and a.count_topic not in a.topics:
        print(f"emiff record: --count-topic {a.count_topic} is not among the recorded topics", file=sys.stderr)
        return 2
    for name, v in (("--duration", a.duration), ("--count", a.count), ("--discover-timeout", a.discover_timeout)):
        if v is not None and v <= 0:
            print(f"emiff record: {name} {v}: expected a positive number", file=sys.stderr)
            return 2
    from replay.out_path import OutputPathError, check_output
    try:
        check_output(a.output, what="-o")
    except OutputPathError as e:
        print(f"emiff record: {e}", file=sys.stderr)
        return 2
    from ros_runtime.ros_env import init_tool
    stop = init_tool()  # SIGINT/SIGTERM set `stop`: finalise the file, exit 0
    import rclpy
    args_meta = {"topics": " ".join(a.topics), "duration": str(a.duration or ""), "count": str(a.count or ""),
                 "count_topic": a.count_topic or ""}
    try:
        counts = record(a.topics, a.output, a.duration, a.count, a.count_topic, a.discover_timeout, stop,
                        metadata={"emiff.record": args_meta})
    except (RecordError, McapIOError) as e:
        print(f"emiff record: {e}", file=sys.stderr)
        return 2
    finally:
        rclpy.try_shutdown()
    for topic in a.topics:
        print(f"  {topic:<42} {counts[topic]:>7}")
    print(f"record summary: messages={sum(counts.values())} file={a.output}", flush=True)
    return 0
