"""Command-line code lives in emiff_cli: no library package parses arguments (docs/architecture.md#packages)."""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIBRARIES = ("emiff_core", "msg_codec", "ros_runtime", "replay", "emiff_infra_node", "emiff_vehicle_node")


def test_only_emiff_cli_parses_arguments():
    parsing = sorted(str(f.relative_to(ROOT)) for pkg in LIBRARIES for f in (ROOT / pkg).rglob("*.py")
                     if re.search(r"^\s*(import argparse|from argparse import)", f.read_text(), re.M))
    assert parsing == [], parsing


def test_every_subcommand_module_is_in_emiff_cli():
    from emiff_cli.main import SUBCOMMANDS
    outside = {name: mod for name, (mod, _) in SUBCOMMANDS.items() if not mod.startswith("emiff_cli.")}
    assert outside == {}, outside
