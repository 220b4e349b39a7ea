"""Hostile dataset folders and output paths through `emiff convert`: each is one line naming the file and the
field (exit 2), no traceback, no hang, nothing written (no OUT, no OUT.partial), the dataset untouched."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.core.dair_fixture import write_dair_fixture

EMIFF = str(Path(sys.executable).with_name("emiff"))
V_INFO = "vehicle-side/data_info.json"


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("pristine") / "dair"
    write_dair_fixture(root)
    return root


def edit_json(path: Path, fn) -> None:
    obj = json.loads(path.read_text())
    fn(obj)
    path.write_text(json.dumps(obj))


def _deep(p: Path) -> None:
    p.write_text("[" * 100_000 + "]" * 100_000)


def _huge_int(p: Path) -> None:
    p.write_text(p.read_text().replace('"2183.4"', "1" + "0" * 400).replace("2183.4", "1" + "0" * 400))


def _far_pose(p: Path) -> None:
    edit_json(p, lambda o: o.__setitem__("translation", [[1e308], [0.0], [0.0]]))


def _negative_stamp(p: Path) -> None:
    edit_json(p, lambda o: o[0].__setitem__("image_timestamp", "-5"))


def _random_jpeg(p: Path) -> None:
    p.write_bytes(os.urandom(2000))


def _fifo(p: Path) -> None:
    p.unlink()
    os.mkfifo(p)


def _outside_link(p: Path) -> None:
    secret = p.parents[3] / "secret.jpg"
    shutil.copy(p, secret)
    p.unlink()
    p.symlink_to(secret)


CASES = {   # name: (file, change, texts the one error line must hold)
    "deep nesting": (V_INFO, _deep, [V_INFO, "nesting too deep"]),
    "10^400 integer": ("vehicle-side/calib/camera_intrinsic/000010.json", _huge_int, ["000010.json", "401 digits"]),
    "1e308 pose": ("vehicle-side/calib/novatel_to_world/000010.json", _far_pose, ["000010.json", "translation"]),
    "negative stamp": (V_INFO, _negative_stamp, [V_INFO, "image_timestamp", "before 2100"]),
    "random bytes as JPEG, size in intrinsics": ("infrastructure-side/image/000205.jpg", _random_jpeg,
                                                 ["000205.jpg", "JPEG"]),
    "FIFO as image": ("vehicle-side/image/000011.jpg", _fifo, ["000011.jpg", "regular"]),
    "image symlinked outside": ("vehicle-side/image/000011.jpg", _outside_link, ["image_path", "inside the dataset"]),
}


@pytest.mark.parametrize("name", list(CASES))
def test_hostile_dataset_is_one_line(pristine, tmp_path, name):
    rel, change, texts = CASES[name]
    root = tmp_path / "dair"
    shutil.copytree(pristine, root, symlinks=True)
    change(root / rel)
    out = tmp_path / "out.mcap"
    r = subprocess.run([EMIFF, "convert", str(root), str(out), "--no-progress"], capture_output=True, text=True,
                       timeout=120)
    lines = [l for l in r.stderr.strip().splitlines() if l.startswith("emiff convert:")]   # (the reader may log)
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, (name, r.returncode, r.stderr[-2000:])
    for t in texts:
        assert t in lines[0], (name, t, lines[0])
    assert not out.exists() and not Path(f"{out}.partial").exists()


def test_empty_split_and_async_k_are_errors(pristine, tmp_path):
    for extra in (["--async-k", "100000"], ["--split", "test_A"]):
        out = tmp_path / "out.mcap"
        r = subprocess.run([EMIFF, "convert", str(pristine), str(out), "--no-progress", *extra], capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 2 and "at least one pair" in r.stderr, (extra, r.stderr)
        assert not out.exists()


def test_output_paths(pristine, tmp_path):
    root = tmp_path / "dair"
    shutil.copytree(pristine, root)
    info = root / "cooperative" / "data_info.json"
    before = info.read_bytes()
    for out, text in ((root, "that is the input"), (info, "inside the input dataset"),
                      (root / "new.mcap", "inside the input dataset")):
        r = subprocess.run([EMIFF, "convert", str(root), str(out), "--no-progress"], capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 2 and text in r.stderr and len(r.stderr.strip().splitlines()) == 1, (out, r.stderr)
    assert info.read_bytes() == before
    assert not list(tmp_path.glob("**/*.partial")) and not (root / "new.mcap").exists()
    nested = tmp_path / "a" / "b" / "out.mcap"            # a missing folder is created
    r = subprocess.run([EMIFF, "convert", str(root), str(nested), "--no-progress"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and nested.is_file(), r.stderr
