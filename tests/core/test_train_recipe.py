"""The GPU recipe pieces of `emiff train`: --backbone-weights, fp32 by default, validation with best.pt and
curves.png, the paper presets' batch/validation defaults. Tiny preset, small images, a synthetic folder."""
import json

import cv2
import pytest
import torch

from emiff_core.checkpoint import load_checkpoint
from emiff_core.model.backbone import ResNet
from emiff_cli.train import build_parser, main as train_main
from emiff_core.train import apply_recipe_defaults
from tests.core.small_train import sample_root, train_args


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return sample_root(tmp_path_factory, pairs=4, seed=3)


def _args(root, out, *extra):
    return train_args(root, out, 1, *extra)


def test_backbone_weights_load_into_both_backbones(tmp_path, data_root):
    torch.manual_seed(7)
    src = ResNet(18)
    sd = {**src.state_dict(), "fc.weight": torch.zeros(1000, 512), "fc.bias": torch.zeros(1000)}  # torchvision layout
    torch.save(sd, tmp_path / "resnet18.pth")
    out = tmp_path / "run"
    assert train_main(_args(data_root, out, "--backbone-weights", str(tmp_path / "resnet18.pth"), "--max-steps", "1",
                            "--lr", "0", "--backbone-lr-mult", "0", "--weight-decay", "0")) == 0
    _, state, _ = load_checkpoint(out / "last.pt")
    for side in ("infra", "vehicle"):     # lr 0: the loaded weights are still there after a step
        assert torch.equal(state[f"{side}.backbone.layer3.1.conv2.weight"], src.layer3[1].conv2.weight)


def test_backbone_weights_wrong_file_is_one_line(tmp_path, data_root, capsys):
    (tmp_path / "junk.pth").write_bytes(b"not a torch file at all")
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7)}, tmp_path / "partial.pth")
    torch.save(ResNet(34).state_dict(), tmp_path / "r34.pth")
    for name, expect in (("junk.pth", "not a torch state dict file"), ("partial.pth", "not a ResNet-18 state dict"),
                         ("r34.pth", "not a ResNet-18 state dict"), ("missing.pth", "no such file")):
        assert train_main(_args(data_root, tmp_path / name, "--backbone-weights", str(tmp_path / name))) == 1
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and expect in err and name in err


def test_validation_keeps_best_and_draws_curves(tmp_path, data_root):
    out = tmp_path / "val"
    assert train_main(_args(data_root, out, "--val-every", "1", "--val-split", "all", "--val-limit", "2")) == 0
    vals = [json.loads(line) for line in (out / "val.jsonl").read_text().splitlines()]
    assert [v["epoch"] for v in vals] == [1, 2] and all(v["frames"] == 2 for v in vals)
    best = load_checkpoint(out / "best.pt")[2]
    scores = [v["car_3d_0.5"] for v in vals]
    assert best["val"]["car_3d_0.5"] == max(scores) and best["epoch"] == vals[scores.index(max(scores))]["epoch"]
    img = cv2.imread(str(out / "curves.png"))
    assert img is not None and img.shape == (360, 1280, 3) and (img < 250).any()
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["amp"] is False                                        # fp32 unless --amp


def test_paper_presets_default_to_the_official_batch_and_validation():
    a = build_parser().parse_args(["--preset", "paper", "--data", "x"])
    apply_recipe_defaults(a)
    assert (a.batch_size, a.val_every, a.amp, a.epochs, a.repeat) == (2, 1, False, 12, 3)
    b = build_parser().parse_args(["--preset", "lite", "--data", "x"])
    apply_recipe_defaults(b)
    assert (b.batch_size, b.val_every) == (1, 0)
