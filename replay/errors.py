"""The root of replay's errors: a caller (the CLI) can catch every replay failure with one `except ReplayError`.
Each error keeps the base it had (ValueError for bad input), so existing `except ValueError` still catches it."""
from __future__ import annotations


class ReplayError(Exception):
    """Root of every replay error; the message names the file, topic or field and what was expected."""
