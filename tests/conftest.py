"""Shared fixtures. Multi-process ROS tests each get their own ROS_DOMAIN_ID, LOCALHOST discovery,
a temporary ROS_LOG_DIR and the shared-memory Fast DDS profile (docs/architecture.md#large-messages-and-shared-memory, docs/architecture.md#test-isolation)."""
from __future__ import annotations

import os
import random
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from ros_runtime.ros_env import ros_env  # noqa: E402

# One random offset per pytest run, then consecutive ids per test: two suites running at once on one
# machine are unlikely to share a domain, and one suite never reuses an id.
# EMIFF_TEST_DOMAIN_BASE (1..101) pins the first id, for developers running several suites side by side.
_FIRST = int(os.environ.get("EMIFF_TEST_DOMAIN_BASE", 0)) - 1
if not 0 <= _FIRST <= 100:
    _FIRST = random.Random(os.getpid()).randrange(101)
_DOMAIN_IDS = iter((_FIRST + i) % 101 + 1 for i in range(10**6))


@pytest.fixture
def ros_domain(tmp_path) -> dict[str, str]:
    """Environment for child processes of one test: its own domain id, log dir and SHM profile."""
    log_dir = tmp_path / "ros_log"
    log_dir.mkdir()
    env = ros_env(domain_id=next(_DOMAIN_IDS), log_dir=log_dir)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def pytest_collection_modifyitems(items) -> None:
    """The `ros` marker is exactly the tests that start ROS 2 processes, i.e. those that take `ros_domain`
    (`pytest -m "not ros"` runs the rest)."""
    for item in items:
        if "ros_domain" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.ros)
