"""The import rules of docs/architecture.md#packages, checked in a fresh interpreter: loading every module of
msg_codec loads neither rclpy nor torch nor ros_runtime; loading every module of ros_runtime loads neither torch
nor msg_codec."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

PROBE = """
import importlib, json, pkgutil, sys
pkg = importlib.import_module({pkg!r})
for m in pkgutil.walk_packages(pkg.__path__, {pkg!r} + "."):
    importlib.import_module(m.name)
print(json.dumps(sorted({{k.split(".")[0] for k in sys.modules}})))
"""


@pytest.mark.parametrize("package, never", [("msg_codec", {"rclpy", "torch", "ros_runtime", "replay", "emiff_core"}),
                                            ("ros_runtime", {"torch", "msg_codec", "replay", "emiff_core"})])
def test_package_loads_nothing_it_must_not_import(package, never):
    out = subprocess.run([sys.executable, "-c", PROBE.format(pkg=package)], capture_output=True, text=True,
                         timeout=120, check=True).stdout
    loaded = set(json.loads(out.strip().splitlines()[-1]))
    assert package in loaded and not (loaded & never), sorted(loaded & never)
