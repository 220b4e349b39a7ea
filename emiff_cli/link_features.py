"""Precomputed infrastructure features for `emiff link --infra precomputed` (the link table on a loaded CPU).

The infrastructure node's own code (emiff_infra_node.core: decode, InfraHalf, the codec) runs over every pair
of the converted MCAP, offline; the result is a copy of that MCAP plus one /infrastructure/emiff/feature
message per pair, stamped with the infrastructure image stamp (as the node stamps it) and logged
`infra_ms` later (a fixed compute time), with the pair index as sequence. `emiff replay` of that topic on the
infrastructure host then puts exactly the node's messages on the link at the real 10 Hz, whatever the CPU
load of the machine; the link, not the infrastructure computer, is what is measured.

    python -m emiff_cli.link_features FEATURES.mcap --start-at WALL_NS --readers 2      (the publisher)

publishes them as the node does (the same topic, type and QoS, ros_runtime.qos.FEATURE_PUB): after `--readers`
matched readers, each message at WALL_NS + (log time - the file's first log time), its header.stamp moved
by the same amount, as `emiff replay --start-at WALL_NS --shift-stamps` moves the camera topics.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from msg_codec.topics import FEATURE, INFRA_CAM_POSE, INFRA_IMAGE, INFRA_INFO
from replay.mcap_io import McapWriter, iter_raw, read_metadata, read_summary

FEATURE_TYPE = "sensor_msgs/msg/CompressedImage"


def close_gaps(src: Path, dst: Path, period_ns: int = 100_000_000, max_gap_ns: int = 1_000_000_000) -> int:
    """Copy a converted MCAP with the gaps between scenes (vehicle stamps more than `max_gap_ns` apart)
    shortened to one `period_ns`, so a real-time replay of several scenes does not sit idle for minutes.
    Every stamp of a pair moves by the same amount (header.stamp and log time; the pair table too), so the
    pairs, their infrastructure-vehicle offsets and the 10 Hz spacing inside a scene are kept. The GT topic is
    left out (the link run scores against the dataset). Returns the span of the vehicle stamps in ns."""
    import json
    from msg_codec.topics import GT_BOXES
    from replay.convert import METADATA_PAIRS
    from replay.player import cdr_stamp_ns, restamp_cdr
    meta = read_metadata(src)
    rows = json.loads(meta[METADATA_PAIRS]["pairs"])
    removed, total = [0], 0
    for prev, row in zip(rows, rows[1:]):
        gap = int(row[0]) - int(prev[0])
        total += gap - period_ns if gap > max_gap_ns else 0
        removed.append(total)
    meta[METADATA_PAIRS] = dict(meta[METADATA_PAIRS], pairs=json.dumps(
        [[int(r[0]) - d, r[1], r[2], int(r[3]) - d] for r, d in zip(rows, removed)]))
    with McapWriter(dst, library="emiff link") as w:
        for m in iter_raw(src):
            if m.topic == GT_BOXES:
                continue
            d = removed[m.sequence]
            w.write(m.topic, m.type_name, restamp_cdr(m.data, cdr_stamp_ns(m.data) - d), m.log_time_ns - d,
                    m.publish_time_ns - d, sequence=m.sequence)
        for name, data in meta.items():
            w.add_metadata(name, data)
    return int(rows[-1][0]) - removed[-1] - int(rows[0][0]) if rows else 0


META = "emiff.link.features"


def ensure_features(input_mcap: Path, out_mcap: Path, checkpoint: str, preset: str, wire: str, zstd: bool,
                    infra_ms: float, device: str, about: dict[str, str]) -> None:
    """precompute() unless OUT already holds the features of the same inputs and settings (its metadata)."""
    want = {**about, "checkpoint": checkpoint, "preset": preset, "wire": wire, "zstd": str(zstd), "infra_ms": str(infra_ms)}
    if out_mcap.is_file() and read_metadata(out_mcap).get(META) == want:
        return
    precompute(input_mcap, out_mcap, checkpoint, preset, wire, zstd, infra_ms, device, want)


def precompute(input_mcap: Path, out_mcap: Path, checkpoint: str, preset: str, wire: str, zstd: bool,
               infra_ms: float, device: str = "cpu", meta: dict[str, str] | None = None) -> int:
    """Write OUT = INPUT + the features (+ metadata META = `meta`); returns the number of features."""
    from geometry_msgs.msg import PoseStamped
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import CameraInfo, CompressedImage
    from emiff_infra_node import core
    from emiff_infra_node.node import FRAME_ID
    from msg_codec.camera import camera_info_arrays, pose_to_T, stamp_to_ns
    from msg_codec.feature_frame import frame_to_msg
    cfg, model = core.load_model(checkpoint, preset, device)
    setting = core.parse_wire(wire, zstd)
    classes = {INFRA_IMAGE: CompressedImage, INFRA_INFO: CameraInfo, INFRA_CAM_POSE: PoseStamped}
    frames: dict[int, dict] = {}
    n = 0
    with McapWriter(out_mcap, library="emiff link precompute") as w:
        for m in iter_raw(input_mcap):
            w.write(m.topic, m.type_name, m.data, m.log_time_ns, m.publish_time_ns, sequence=m.sequence)
            if m.topic not in classes:
                continue
            got = frames.setdefault(m.sequence, {})
            got[m.topic] = deserialize_message(m.data, classes[m.topic])
            if len(got) < len(classes):
                continue
            del frames[m.sequence]
            K, _, width, height = camera_info_arrays(got[INFRA_INFO])
            stamp = stamp_to_ns(got[INFRA_IMAGE].header.stamp)
            inp = core.InfraInput(bytes(got[INFRA_IMAGE].data), K, (width, height), pose_to_T(got[INFRA_CAM_POSE]), stamp)
            out = core.run_infra(cfg, model, inp, n, setting)
            msg = frame_to_msg(out.frame, stamp, FRAME_ID, setting.format)
            w.write(FEATURE, FEATURE_TYPE, serialize_message(msg), stamp + int(infra_ms * 1e6), sequence=m.sequence)
            n += 1
        for name, data in read_metadata(input_mcap).items():
            w.add_metadata(name, data)
        w.add_metadata(META, meta or {})
    return n


STAMP_OFFSET = 260          # stamp_ns (int64 LE) inside the feature frame (msg_codec/feature_frame.py layout)


def restamp_feature(cdr: bytes, shift_ns: int) -> bytes:
    """A serialized feature message with header.stamp and the frame's stamp_ns moved by `shift_ns` (and the
    frame's CRC32 recomputed): the vehicle node pairs by the frame's stamp."""
    import struct
    import zlib
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import CompressedImage
    from msg_codec.camera import ns_to_stamp, stamp_to_ns
    msg = deserialize_message(cdr, CompressedImage)
    frame = bytearray(msg.data)
    stamp, = struct.unpack_from("<q", frame, STAMP_OFFSET)
    struct.pack_into("<q", frame, STAMP_OFFSET, stamp + shift_ns)
    struct.pack_into("<I", frame, len(frame) - 4, zlib.crc32(frame[:-4]))
    msg.data = bytes(frame)
    msg.header.stamp = ns_to_stamp(stamp_to_ns(msg.header.stamp) + shift_ns)
    return serialize_message(msg)


def writer_qos(depth: int = 0, lifespan_ms: float = 0.0, best_effort: bool = False):
    """The node's feature writer QoS (ros_runtime.qos.FEATURE_PUB), optionally with another history depth, a lifespan
    (samples older than that leave the writer's history: no resends of stale features) or BEST_EFFORT
    (which only matches BEST_EFFORT readers: not the vehicle node's); for the link table's QoS rows."""
    import copy
    from rclpy.duration import Duration
    from rclpy.qos import ReliabilityPolicy
    from ros_runtime.qos import FEATURE_PUB as FEATURE_QOS
    q = copy.copy(FEATURE_QOS)
    if depth > 0:
        q.depth = depth
    if lifespan_ms > 0:
        q.lifespan = Duration(nanoseconds=int(lifespan_ms * 1e6))
    if best_effort:
        q.reliability = ReliabilityPolicy.BEST_EFFORT
    return q


def publish(path: Path, start_at_ns: int, readers: int, stop, qos=None) -> int:
    """The publisher half (rclpy initialised): returns the number of features sent."""
    import rclpy
    from rclpy.duration import Duration
    from sensor_msgs.msg import CompressedImage
    node = rclpy.create_node("emiff_link_features")
    pub = node.create_publisher(CompressedImage, FEATURE, qos or writer_qos())
    try:
        while pub.get_subscription_count() < readers and not stop.is_set():
            stop.wait(0.05)
        shift = start_at_ns - read_summary(path).start_ns
        t0_mono = time.monotonic_ns() + start_at_ns - time.time_ns()
        n = 0
        ready = [(m.log_time_ns, restamp_feature(m.data, shift)) for m in iter_raw(path, [FEATURE])]
        for log_time_ns, data in ready:
            while not stop.is_set() and time.monotonic_ns() < t0_mono + log_time_ns + shift - start_at_ns:
                stop.wait(0.002)
            if stop.is_set():
                break
            pub.publish(data)
            n += 1
        pub.wait_for_all_acked(Duration(seconds=5))
        print(f"link_features: sent {n} features", flush=True)
        stop.wait()        # stay up: the link run stops every process at its end
        return n
    finally:
        node.destroy_node()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m emiff_cli.link_features", description="publish precomputed features")
    p.add_argument("mcap", type=Path)
    p.add_argument("--start-at", type=int, required=True, metavar="WALL_NS")
    p.add_argument("--readers", type=int, default=1)
    p.add_argument("--depth", type=int, default=0, help="writer history depth (default: the node's)")
    p.add_argument("--lifespan-ms", type=float, default=0.0, help="writer lifespan (default: none, as the node)")
    a = p.parse_args(argv)
    from ros_runtime.ros_env import init_tool
    stop = init_tool()
    import rclpy
    try:
        publish(a.mcap, a.start_at, a.readers, stop, writer_qos(a.depth, a.lifespan_ms))
    finally:
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
