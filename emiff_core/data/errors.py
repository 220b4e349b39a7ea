"""The one exception of the DAIR-V2X-C reader.

Every problem with a dataset file (missing, bad JSON, missing key, wrong shape, not a number, missing
image) is a DatasetError whose message is one line naming the file, the field inside it, what was
expected and what was found:

    .../vehicle-side/calib/lidar_to_camera/000010.json: rotation: expected a 3x3 list of numbers, got 2x3
"""
from __future__ import annotations

from emiff_core.errors import EmiffCoreError


class DatasetError(EmiffCoreError):
    """A DAIR-V2X-C file is missing or malformed: `<path>: <field>: expected <what>, got <what>`."""

    def __init__(self, path: object, field: str, expected: str, got: str):
        self.path = str(path)
        self.field = field
        self.expected = expected
        self.got = got
        # one line whatever the pieces hold (a JSON error text or a file name may carry newlines)
        msg = f"{self.path}: {field}: expected {expected}, got {got}"
        super().__init__(" ".join(msg.split()))

    def __reduce__(self):
        # keep the exception picklable (DataLoader workers send errors back to the main process)
        return (type(self), (self.path, self.field, self.expected, self.got))
