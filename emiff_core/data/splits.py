"""Cooperative split files (`cooperative-split-data.json`, docs/architecture.md#the-dair-v2x-c-folder).

The file maps split names to lists of ids; `cooperative_split[split]` holds the **vehicle** frame ids of
the pairs, and a pair is kept when its vehicle id is listed (VICDataset.get_split), in data_info order.

`official-cooperative-split-data.json` next to this file is a copy of the DAIR-V2X toolkit's
`data/split_datas/cooperative-split-data.json` (AIR-THU/DAIR-V2X, Apache-2.0), bundled so that a real
DAIR-V2X-C download needs no extra file.
"""
from __future__ import annotations

from pathlib import Path

from emiff_core.data.errors import DatasetError
from emiff_core.data.parse import describe, field, read_json

BUNDLED_SPLIT_FILE = Path(__file__).with_name("official-cooperative-split-data.json")
ROOT_SPLIT_NAME = "cooperative-split-data.json"   # what `emiff sample` writes into its folder


def resolve_split_file(root: Path | str, split_file: Path | str | None = None) -> Path:
    """Explicit `split_file` > ROOT/cooperative-split-data.json if present > the bundled official copy."""
    if split_file is not None:
        return Path(split_file)
    in_root = Path(root) / ROOT_SPLIT_NAME
    return in_root if in_root.is_file() else BUNDLED_SPLIT_FILE


def cooperative_split_ids(split_file: Path | str, split: str) -> frozenset[str]:
    """The vehicle ids of `cooperative_split[split]` as 6-digit strings."""
    path = Path(split_file)
    data = read_json(path, "the split argument")
    table = field(data, "cooperative_split", path)
    if not isinstance(table, dict):
        raise DatasetError(path, "cooperative_split", "an object of split name -> id list", describe(table))
    if split not in table:
        raise DatasetError(path, f"cooperative_split.{split}", f"one of {sorted(table)} or 'all'", repr(split))
    ids = table[split]
    if not isinstance(ids, list):
        raise DatasetError(path, f"cooperative_split.{split}", "a list of ids", describe(ids))
    out = set()
    for n, fid in enumerate(ids):
        # ids are strings in the released file; a bare integer is accepted and zero-padded
        if isinstance(fid, int) and not isinstance(fid, bool) and fid >= 0:
            fid = f"{fid:06d}"
        if not isinstance(fid, str) or len(fid) != 6 or not fid.isdigit():
            raise DatasetError(path, f"cooperative_split.{split}[{n}]", "a 6-digit id string", describe(fid))
        out.add(fid)
    return frozenset(out)
