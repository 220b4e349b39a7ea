"""A recording of the detections topic -> DAIR-V2X result JSONs (docs/architecture.md#files), for `emiff eval --mcap`
and the demo summary.

Which vehicle frame a detections message belongs to comes from its stamp (= vehicle image stamp, docs/architecture.md#topics-frames-and-stamps) and
the `emiff.pairs` metadata that `emiff convert` writes ([[vehicle_stamp_ns, vehicle_id, infra_id,
infra_stamp_ns], ...]); `emiff demo` copies it into its recording. A recording without it can borrow it from
the converted input (`pairs_from`). ab_cost (bytes sent for the frame, docs/evaluation.md#ab-bytes-per-frame) is the feature
payload the vehicle node used, from its /diagnostics; without diagnostics, the payload of the recorded feature
with the pair's infrastructure stamp; 0 for a vehicle-only frame or when ab_from_features is False.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from msg_codec.box_frame import CRC_SIZE as BOX_CRC_SIZE, HEADER_SIZE as BOX_HEADER_SIZE, is_box_format
from msg_codec.feature_frame import CRC_SIZE, HEADER_SIZE
from msg_codec.signing import SUFFIX as SIGNED_SUFFIX, TRAILER_SIZE
from msg_codec.topics import DETECTIONS, DIAGNOSTICS, FEATURE
from replay.errors import ReplayError
from replay.pairs_meta import METADATA_PAIRS, PairRow, decode_pairs
from replay.mcap_io import McapIOError, exact_cdr, iter_raw, msg_class, read_metadata

if TYPE_CHECKING:   # the ROS message modules load only when a recording is read
    from msg_codec.diagnostics import FrameDiagnostics



class RecordResultsError(ReplayError, ValueError):
    """A recording that cannot be turned into results; the message names the file and what is missing."""


@dataclass
class FrameRecord:
    stamp_ns: int
    vehicle_id: str
    boxes: np.ndarray            # (N, 7) vehicle_lidar
    scores: np.ndarray           # (N,)
    diag: FrameDiagnostics | None  # the vehicle node's /diagnostics record for this frame


@dataclass
class Recording:
    frames: list[FrameRecord]                                    # detections in recorded order, first per stamp
    features: dict[int, tuple[int, int]] = field(default_factory=dict)   # stamp -> (payload B, message B)
    infra_diag: list[FrameDiagnostics] = field(default_factory=list)
    pairs: list[PairRow] = field(default_factory=list)           # the emiff.pairs rows
    duplicates: int = 0                                          # detections of a stamp seen before
    unknown: int = 0                                             # detections whose stamp is no pair's
    notes: list[str] = field(default_factory=list)               # an unfinished file: what was recovered


def pairs_table(path, pairs_from=None) -> list[PairRow]:
    """The emiff.pairs rows of `path`, else of `pairs_from`; RecordResultsError if neither has them."""
    for src in (path, pairs_from):
        if src is None:
            continue
        meta = read_metadata(src).get(METADATA_PAIRS)
        if meta is not None:
            try:
                return decode_pairs(meta, str(src))
            except McapIOError as e:
                raise RecordResultsError(str(e)) from None
    raise RecordResultsError(f"{path}: no {METADATA_PAIRS!r} metadata to map detection stamps to frame ids; "
                             "pass the converted input MCAP as pairs_from (emiff demo recordings carry it)")


def read_recording(path, pairs_from=None) -> Recording:
    """Detections, the nodes' diagnostics and the feature sizes of a recording."""
    from rclpy.serialization import deserialize_message
    from msg_codec.camera import stamp_to_ns
    from msg_codec.diagnostics import INFRA_NODE, VEHICLE_NODE, read_frame_diagnostics
    from msg_codec.markers import marker_array_to_boxes
    rows = pairs_table(path, pairs_from)
    ids = {r.vehicle_stamp_ns: r.vehicle_id for r in rows}
    rec, vdiag, seen = Recording([], pairs=rows), {}, set()
    for m in iter_raw(path, [DETECTIONS, FEATURE, DIAGNOSTICS], rec.notes):
        msg = deserialize_message(m.data, msg_class(m.type_name))
        if m.topic == DIAGNOSTICS:
            v, i = read_frame_diagnostics(msg, VEHICLE_NODE), read_frame_diagnostics(msg, INFRA_NODE)
            if v is not None:
                vdiag.setdefault(v.stamp_ns, v)
            if i is not None:
                rec.infra_diag.append(i)
        elif m.topic == FEATURE:
            stamp = stamp_to_ns(msg.header.stamp)
            sig = TRAILER_SIZE if msg.format.endswith(SIGNED_SUFFIX) else 0    # a signature is not payload
            framing = BOX_HEADER_SIZE + BOX_CRC_SIZE if is_box_format(msg.format) else HEADER_SIZE + CRC_SIZE
            rec.features.setdefault(stamp, (len(msg.data) - framing - sig, len(exact_cdr(m.data, type(msg)))))
        else:
            boxes, scores, stamp = marker_array_to_boxes(msg)
            if stamp not in ids:
                rec.unknown += 1
            elif stamp in seen:
                rec.duplicates += 1
            else:
                seen.add(stamp)
                rec.frames.append(FrameRecord(stamp, ids[stamp], boxes, scores, None))
    for fr in rec.frames:
        fr.diag = vdiag.get(fr.stamp_ns)
    return rec


def ab_cost(fr: FrameRecord, rec: Recording, infra_stamp: dict[int, int]) -> int:
    """Feature payload bytes used for this frame (0 when vehicle-only)."""
    if fr.diag is not None and "feature_payload_bytes" in fr.diag.values:
        return fr.diag.feature_payload_bytes
    return rec.features.get(infra_stamp.get(fr.stamp_ns, -1), (0, 0))[0]


def mcap_to_results(mcap_path, out_dir, ab_from_features: bool = True, pairs_from=None) -> Path:
    """Write OUT_DIR/{vehicle_id}.json for every recorded detections message; returns out_dir."""
    from emiff_core.results import write_results
    try:
        rec = read_recording(mcap_path, pairs_from)
    except McapIOError as e:
        raise RecordResultsError(str(e)) from None
    for note in rec.notes:
        print(f"emiff: {note}", file=sys.stderr, flush=True)
    if not rec.frames:
        raise RecordResultsError(f"{mcap_path}: no {DETECTIONS} message with a known frame stamp "
                                 f"({rec.unknown} with unknown stamps)")
    infra_stamp = {r.vehicle_stamp_ns: r.infra_stamp_ns for r in rec.pairs}
    out = Path(out_dir)
    for fr in rec.frames:
        ab = ab_cost(fr, rec, infra_stamp) if ab_from_features else 0
        write_results(out, fr.vehicle_id, fr.boxes, fr.scores, ab)
    return out
