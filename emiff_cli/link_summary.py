"""The numbers of one `emiff link` run, from its two recordings, the packet capture and the veth counters.

- OUT/link.mcap: the vehicle host's recording (detections, vehicle diagnostics) and the infrastructure
  host's (features, infra diagnostics) in one file, with the pair table (`emiff.pairs`) moved by the
  replays' stamp shift, so `emiff eval --mcap OUT/link.mcap --data ... --split ...` scores it;
- wire_bytes_per_frame: bytes the infrastructure host's veth end sent between the replays' first message
  and the last detection (Ethernet frames: IP, UDP and RTPS headers, fragments, retransmissions, discovery
  and control), divided by the frames; the capture splits them by class and topic;
- feature latency: header.stamp of the feature (= the infrastructure image stamp = the wall-clock instant the
  infrastructure replay sent that image) -> the last fragment of the feature sample arriving on the vehicle
  host's interface (kernel timestamp); link latency: the DDS write (RTPS source timestamp) -> the same instant.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from replay.convert import METADATA_PAIRS
from replay.mcap_io import McapWriter, exact_cdr, iter_raw, msg_class, read_metadata, read_summary

FEATURE = "/infrastructure/emiff/feature"
# what the merged file keeps (the recorders' pose subscriptions only make their replays wait for them)
KEPT = ["/vehicle/emiff/detections", "/diagnostics", FEATURE, "/infrastructure/diagnostics"]


def _pct(values) -> dict[str, float]:
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    return {"p50": round(float(np.percentile(v, 50)), 2), "p95": round(float(np.percentile(v, 95)), 2)} if v.size else {}


def stamp_shift_ns(input_mcap: Path, start_at_ns: int) -> int:
    """What `emiff replay --start-at T --shift-stamps` added to every stamp (replay/player.py)."""
    return start_at_ns - read_summary(input_mcap).start_ns


def merge_recordings(parts: list[Path], input_mcap: Path, out_mcap: Path, shift_ns: int, meta: dict[str, str]) -> None:
    """One MCAP of both hosts' recordings + the shifted pair table (parts that are missing are skipped)."""
    rows = json.loads(read_metadata(input_mcap)[METADATA_PAIRS]["pairs"])
    shifted = [[int(r[0]) + shift_ns, r[1], r[2], int(r[3]) + shift_ns] for r in rows]
    classes: dict[str, type] = {}
    with McapWriter(out_mcap, library="emiff link") as w:
        for part in parts:
            if not part.is_file():
                continue
            for m in iter_raw(part, KEPT):
                cls = classes.setdefault(m.type_name, msg_class(m.type_name))
                w.write(m.topic, m.type_name, exact_cdr(m.data, cls), m.log_time_ns, m.publish_time_ns)
        w.add_metadata(METADATA_PAIRS, {"pairs": json.dumps(shifted)})
        w.add_metadata("emiff.link", meta)


def feature_sizes(infra_mcap: Path) -> dict[int, tuple[int, int]]:
    """stamp -> (tensor payload B, serialized message B) of every feature the infrastructure host sent."""
    from rclpy.serialization import deserialize_message
    from msg_codec.feature_frame import CRC_SIZE, HEADER_SIZE
    out = {}
    if not infra_mcap.is_file():
        return out
    for m in iter_raw(infra_mcap, [FEATURE]):
        msg = deserialize_message(m.data, msg_class(m.type_name))
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        out.setdefault(stamp, (len(msg.data) - HEADER_SIZE - CRC_SIZE, len(exact_cdr(m.data, type(msg)))))
    return out


def window(wire: dict, key: str, marks: dict) -> dict[str, int]:
    """A capture table summed over the measured window (the replays' start to the end mark)."""
    from emiff_cli.link_wire import window_sum
    if key not in wire:
        return {}
    return window_sum(wire[key], wire["bin_ns"], marks["start"]["t_ns"], marks["window"]["t_ns"])


def wire_numbers(wire: dict, marks: dict, frames: int, sent: dict[int, tuple[int, int]]) -> dict:
    """Bytes per frame on the link (veth counters, capture classes) and the feature's latency and delivery."""
    d_infra = {k: marks["window"]["infra"][k] - marks["start"]["infra"][k] for k in marks["end"]["infra"]}
    d_vehicle = {k: marks["window"]["vehicle"][k] - marks["start"]["vehicle"][k] for k in marks["end"]["vehicle"]}
    d_all = marks["end"]["infra"]["tx_bytes"] - marks["setup"]["infra"]["tx_bytes"]
    per = max(frames, 1)
    first: dict[int, dict] = {}     # stamp -> the first complete copy of that feature on the vehicle interface
    for s in wire.get("samples", []):
        if s["topic"] in (FEATURE, "rt" + FEATURE) and s.get("complete_ns") is not None and s.get("stamp_ns") in sent:
            if s["stamp_ns"] not in first or s["complete_ns"] < first[s["stamp_ns"]]["complete_ns"]:
                first[s["stamp_ns"]] = s
    done = list(first.values())
    setup = {k: marks["start"]["infra"][k] - marks["setup"]["infra"][k] for k in ("tx_bytes", "tx_packets")}
    return {
        "wire_bytes_per_frame": round(d_infra["tx_bytes"] / per, 1),
        "wire_packets_per_frame": round(d_infra["tx_packets"] / per, 2),
        "vehicle_to_infra_bytes_per_frame": round(d_vehicle["tx_bytes"] / per, 1),
        "qdisc_drops": {side: marks["end"][side]["qdisc_drops"] - marks["start"][side]["qdisc_drops"]
                        for side in ("infra", "vehicle")},
        "startup_bytes": {"infra_tx": setup["tx_bytes"]},
        "infra_tx_bytes_whole_run": d_all,
        "window_s": round((marks["window"]["t_ns"] - marks["start"]["t_ns"]) / 1e9, 2),
        "capture_bytes_per_frame": {k: round(v / per, 1) for k, v in sorted(window(wire, "bytes", marks).items())},
        "data_bytes_per_frame_by_topic": {k: round(v / per, 1) for k, v in
                                          sorted(window(wire, "data_bytes_by_topic", marks).items())},
        "data_bytes_by_topic_whole_run": {k: sum(v.values()) for k, v in wire.get("data_bytes_by_topic", {}).items()},
        "capture_dropped": wire.get("capture_dropped"),
        "udp_rcvbuf_errors": {side: marks["end"][side].get("udp_rcvbuf_errors", 0) - marks["start"][side].get(
            "udp_rcvbuf_errors", 0) for side in ("infra", "vehicle")},
        "features_sent": len(sent),
        "features_delivered": len(done),
        "feature_latency_ms": _pct([(s["complete_ns"] - s["stamp_ns"]) / 1e6 for s in done]),
        "link_latency_ms": _pct([(s["complete_ns"] - s["source_ns"]) / 1e6 for s in done if s.get("source_ns")]),
    }


def frame_numbers(mcap: Path, pairs, results_dir: Path) -> dict:
    """fused / vehicle-only, AP of the recorded detections (GT from the dataset), vehicle timings."""
    from emiff_cli.demo import summarize
    s, rec = summarize(mcap, pairs, results_dir)
    vd = [fr.diag.values if fr.diag is not None else {} for fr in rec.frames]   # as published (strings)
    reasons: dict[str, int] = {}
    for d in vd:
        reasons[d.get("reason", "?")] = reasons.get(d.get("reason", "?"), 0) + 1
    return {"frames": s["frames"], "fused": s["fused"], "vehicle_only": s["vehicle_only"], "reasons": reasons,
            "ap_3d_0.5": s["ap_3d_0.5"], "ap_bev_0.5": s["ap_bev_0.5"],
            "vehicle_waited_ms": s["latency_ms"].get("vehicle.waited_ms", {}),
            "vehicle_frame_ms": s["latency_ms"].get("vehicle.frame_ms", {}),
            "feature_age_ms": _pct([float(d["feature_age_ms"]) for d in vd if float(d.get("feature_age_ms", -1)) >= 0])}


def infra_frame_ms(infra_mcap: Path) -> dict:
    from rclpy.serialization import deserialize_message
    from msg_codec.diagnostics import diagnostic_values
    vals = []
    if infra_mcap.is_file():
        for m in iter_raw(infra_mcap, ["/infrastructure/diagnostics"]):
            d = diagnostic_values(deserialize_message(m.data, msg_class(m.type_name)), "emiff_infra_node")
            vals.append(float(d["frame_ms"]) if d and "frame_ms" in d else None)
    return _pct(vals)


def print_summary(s: dict) -> None:
    print(f"link {s['rate']} each way ({s['wire']}): frames {s['frames']}, fused {s['fused']}, "
          f"vehicle-only {s['vehicle_only']}")
    print(f"feature: {s['feature_payload_bytes']:.0f} B tensor, {s['feature_message_bytes']:.0f} B serialized; "
          f"{s['features_delivered']}/{s['features_sent']} delivered")
    print(f"wire (infrastructure -> vehicle, veth counter): {s['wire_bytes_per_frame']:.0f} B per frame, "
          f"qdisc drops {s['qdisc_drops']['infra']}")
    for k, v in s["capture_bytes_per_frame"].items():
        print(f"  {k:<16} {v:>12.0f} B per frame")
    lat, link = s["feature_latency_ms"], s["link_latency_ms"]
    if lat:
        print(f"feature latency ms (stamp -> vehicle interface) p50 {lat['p50']:.1f} p95 {lat['p95']:.1f}; "
              f"DDS write -> vehicle interface p50 {link.get('p50', float('nan')):.1f} p95 {link.get('p95', float('nan')):.1f}")
    print(f"AP_BEV@0.5 {s['ap_bev_0.5']:.2f}  AP_3D@0.5 {s['ap_3d_0.5']:.2f}  (DAIR-V2X protocol, overall)")
    print(f"left behind: {s['left_behind']}")
