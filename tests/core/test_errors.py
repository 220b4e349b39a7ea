"""emiff_core has one exception root: every input error of the package is an EmiffCoreError (a ValueError)."""
import pickle

from emiff_core.checkpoint import CheckpointError
from emiff_core.data.errors import DatasetError
from emiff_core.data.pipeline import ImageError
from emiff_core.errors import EmiffCoreError
from emiff_core.evaluate import EvalError
from emiff_core.results import ResultsError


def test_one_root_for_the_package():
    for cls in (CheckpointError, DatasetError, ImageError, EvalError, ResultsError):
        assert issubclass(cls, EmiffCoreError) and issubclass(cls, ValueError), cls
    e = pickle.loads(pickle.dumps(DatasetError("a/b.json", "rotation", "a 3x3 list", "2x3")))  # DataLoader workers
    assert isinstance(e, EmiffCoreError) and str(e) == "a/b.json: rotation: expected a 3x3 list, got 2x3"
