"""Checkpoints are validated (structure, config ranges, finite weights) before a model is built: through
`emiff eval --checkpoint` and the infrastructure node, each defect is one line naming the file and the field,
exit 2, and a failed eval leaves no temp folder."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests.core.dair_fixture import write_dair_fixture

EMIFF = str(Path(sys.executable).with_name("emiff"))
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    from emiff_core.checkpoint import save_checkpoint
    from emiff_core.model.config import resolve
    from emiff_core.model.detector import EmiffDetector
    d = tmp_path_factory.mktemp("ck")
    cfg = resolve("tiny")
    path = save_checkpoint(d / "good.pt", EmiffDetector(cfg), cfg)
    root = d / "dair"
    write_dair_fixture(root)
    return torch.load(path, weights_only=True), root


def variants(blob: dict) -> list[tuple[str, dict, str]]:
    """(name, blob, text the error line must contain)."""
    cfg = dict(blob["config"])
    first = next(iter(blob["model"]))
    nan_model = dict(blob["model"])
    nan_model[next(k for k, v in nan_model.items() if v.is_floating_point())] = torch.full((2,), float("nan"))
    return [("no config", {k: v for k, v in blob.items() if k != "config"}, "field 'config'"),
            ("no model", {k: v for k, v in blob.items() if k != "model"}, "field 'model'"),
            ("model not a dict", {**blob, "model": [1, 2]}, "field 'model'"),
            ("non-tensor value", {**blob, "model": {**blob["model"], first: 3}}, f"model entry {first!r}"),
            ("channels 0", {**blob, "config": {**cfg, "channels": 0, "ccr": 1}}, "config channels 0"),
            ("image_size 0x0", {**blob, "config": {**cfg, "image_size": [0, 0]}}, "config image_size"),
            ("NaN weights", {**blob, "model": nan_model}, "NaN"),
            ("wrong shapes", {**blob, "model": {k: v[..., :1] if v.ndim else v for k, v in blob["model"].items()}},
             "weights do not fit")]


def test_eval_refuses_bad_checkpoints_in_one_line(base, tmp_path):
    blob, root = base
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {**os.environ, "TMPDIR": str(tmp), "PYTHONPATH": str(REPO)}
    for name, bad, expect in variants(blob):
        path = tmp_path / f"{name.replace(' ', '_')}.pt"
        torch.save(bad, path)
        r = subprocess.run([EMIFF, "eval", "--checkpoint", str(path), "--data", str(root), "--split", "all"],
                           capture_output=True, text=True, env=env, timeout=300)
        lines = [l for l in r.stderr.strip().splitlines() if l.startswith("emiff eval:")]   # (the reader may log)
        assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, (name, r.returncode, r.stderr[-2000:])
        assert str(path) in lines[0] and expect in lines[0], (name, lines[0])
        assert list(tmp.iterdir()) == [], f"{name}: eval left {list(tmp.iterdir())}"


@pytest.mark.ros
def test_infra_node_refuses_image_size_zero(base, ros_domain, tmp_path):
    blob, _ = base
    path = tmp_path / "zero.pt"
    torch.save({**blob, "config": {**blob["config"], "image_size": [0, 0]}}, path)
    r = subprocess.run([sys.executable, "-m", "emiff_infra_node", "--ros-args", "-p", f"checkpoint:={path}"],
                       env=ros_domain, capture_output=True, text=True, timeout=300, cwd=REPO)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "config image_size" in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
