"""The `emiff.pairs` MCAP metadata record: which pair each vehicle stamp belongs to, written by `emiff convert`
(copied by `emiff demo` into its recording) and read by the player (vehicle stamps, lock-step) and by
replay/record_results.py (detections -> result files). One typed row, one writer, one reader.

Stored as MCAP metadata `emiff.pairs` with string values: `columns` (the field names), `pairs` (JSON rows
[vehicle_stamp_ns, vehicle_id, infra_id, infra_stamp_ns], in data_info order) and `count`.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

from replay.mcap_io import McapIOError

METADATA_PAIRS = "emiff.pairs"
COLUMNS = ("vehicle_stamp_ns", "vehicle_id", "infra_id", "infra_stamp_ns")


@dataclass(frozen=True)
class PairRow:
    vehicle_stamp_ns: int     # the vehicle image stamp: the stamp of every vehicle message and of the detections
    vehicle_id: str           # 6-digit DAIR-V2X frame ids
    infra_id: str
    infra_stamp_ns: int       # the infrastructure image stamp (the feature's stamp)


def encode_pairs(rows: list[PairRow]) -> dict[str, str]:
    """Rows -> the metadata record's values."""
    data = [[int(r.vehicle_stamp_ns), str(r.vehicle_id), str(r.infra_id), int(r.infra_stamp_ns)] for r in rows]
    return {"columns": ",".join(COLUMNS), "pairs": json.dumps(data), "count": str(len(data))}


def decode_pairs(meta: dict[str, str], where: str) -> list[PairRow]:
    """The metadata record's values -> rows; McapIOError naming `where` (the file) if they are malformed."""
    try:
        rows = json.loads(meta["pairs"])
        out = [PairRow(int(r[0]), str(r[1]), str(r[2]), int(r[3])) for r in rows if len(r) == len(COLUMNS)]
        if len(out) != len(rows):
            raise ValueError(f"rows of {len(COLUMNS)} values expected")
    except (KeyError, ValueError, TypeError, IndexError) as e:
        raise McapIOError(f"{where}: metadata {METADATA_PAIRS} is malformed ({e!r}); expected JSON rows "
                          f"[{', '.join(COLUMNS)}]") from None
    return out
