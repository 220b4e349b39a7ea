"""What the training tests share: small images (a tiny step well under a second; the config, and so the
checkpoint, records them) and a small synthetic DAIR-V2X-C-format folder written by `emiff sample`."""
from __future__ import annotations

from pathlib import Path

SMALL = ["--set", "image_size=[128,72]", "--set", "train_scales=[[120,68],[136,76]]"]
SMALL_CFG = dict(image_size=(128, 72), train_scales=((120, 68), (136, 76)))


def sample_root(tmp_path_factory, pairs: int, seed: int) -> Path:
    """A fresh `emiff sample` folder of `pairs` pairs at 256x144."""
    from emiff_cli.sample_cmd import main as sample_main
    root = tmp_path_factory.mktemp("syn") / "dair"
    assert sample_main([str(root), "--pairs", str(pairs), "--seed", str(seed), "--image-size", "256x144"]) == 0
    return root


def train_args(root, out, seed: int, *extra: str) -> list[str]:
    """`emiff train` arguments for two 1-pass epochs of the tiny preset on 2 pairs of `root`."""
    return ["--preset", "tiny", "--data", str(root), "--split", "all", "--limit", "2", "--out", str(out),
            "--epochs", "2", "--repeat", "1", "--device", "cpu", "--seed", str(seed), "--threads", "1", *SMALL, *extra]
