"""DAIR-V2X-C cooperative reader (dair.py), its error (errors.py), split files (splits.py) and hand-off types."""
from emiff_core.data.dair import CAR_TYPES, load_pairs
from emiff_core.data.errors import DatasetError
from emiff_core.data.jpeg import jpeg_size
from emiff_core.data.splits import BUNDLED_SPLIT_FILE, cooperative_split_ids, resolve_split_file
from emiff_core.data.types import CameraCalib, PairSample

__all__ = ["CAR_TYPES", "BUNDLED_SPLIT_FILE", "CameraCalib", "DatasetError", "PairSample",
           "cooperative_split_ids", "jpeg_size", "load_pairs", "resolve_split_file"]
