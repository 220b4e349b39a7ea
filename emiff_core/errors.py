"""The root of emiff_core's exceptions. Every error about input a user gave the package (a dataset file, an
image, a checkpoint, a result file, evaluator input) is an EmiffCoreError whose message is one line naming the
file or field and what was expected, so a command outside the package catches one type and prints it; anything
else (a bug) keeps its traceback."""
from __future__ import annotations


class EmiffCoreError(ValueError):
    """Bad input to emiff_core; see the subclasses (DatasetError, ImageError, CheckpointError, ResultsError,
    EvalError)."""
