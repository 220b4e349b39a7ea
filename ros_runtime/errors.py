"""The root of ros_runtime's errors (bad parameters, unreadable QoS text)."""
from __future__ import annotations


class RosRuntimeError(ValueError):
    """Root of every ros_runtime error; one line that names the parameter or text and what was expected."""
