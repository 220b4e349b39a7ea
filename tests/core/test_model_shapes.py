"""Paper-preset shapes and parameter counts (docs/model.md, docs/model.md#parameter-counts), all on the meta device."""
import pytest
import torch

from emiff_core.model.backbone import ResNet, stage_channels
from emiff_core.model.ccm import CCM
from emiff_core.model.compressor import FCDecoder, FCEncoder
from emiff_core.model.config import resolve
from emiff_core.model.fpn import FPN
from emiff_core.model.mca import MFC
from emiff_core.model.multiscale import MultiScaleBlock
from emiff_cli.model_cmd import main as summary_main
from emiff_core.model.summary import summarize


def n_params(m):
    return sum(p.numel() for p in m.parameters())


@pytest.fixture(scope="module")
def paper():
    return summarize(resolve("paper"))


def _row(s, name):
    return next(r for r in s["modules"] if r["module"] == name)


def test_paper_shapes_at_960x540(paper):
    assert paper["padded_hw"] == [544, 960]
    assert _row(paper, "infra.neck")["shape"] == "[1, 64, 136, 240]"                     # P2 (docs/model.md#backbones-and-fpn)
    assert _row(paper, "vehicle.neck")["shape"] == ("[1, 64, 136, 240] [1, 64, 68, 120] "
                                                    "[1, 64, 34, 60] [1, 64, 17, 30]")
    assert paper["transmitted_shape"] == [1, 1, 68, 120] and paper["transmitted_bytes"] == 32640   # docs/model.md#fc-feature-compressor
    assert _row(paper, "vehicle.ms_block")["shape"] == _row(paper, "vehicle.neck")["shape"]       # f^M (docs/model.md#fc-feature-compressor)
    assert _row(paper, "vehicle.mfc_i")["shape"] == " ".join(["[1, 64, 136, 240]"] * 4)          # docs/model.md#mca-mfc-and-mfs
    assert paper["volume_shape"] == [1, 64, 248, 288, 12]                                         # docs/model.md#voxel-fusion
    assert _row(paper, "vehicle.neck3d")["shape"] == "[1, 256, 288, 248]"                         # BEV (docs/model.md#3d-neck-head-and-losses)


def test_paper_parameter_counts(paper):
    assert paper["params_2d"] == 49_609_807
    assert paper["params_total"] == 57_138_275
    assert round(paper["params_2d_paper"] / 1e6, 2) == 49.31            # without the 8 DCN main weights
    assert paper["params_2d"] - paper["params_2d_paper"] == 8 * 36_864
    assert 123.0e9 < paper["macs_2d"] < 123.8e9                           # docs/model.md#parameter-counts: about 123.4 G


def test_module_parameter_counts():
    with torch.device("meta"):
        assert n_params(ResNet(50)) == 23_508_032
        assert n_params(ResNet(101)) == 42_500_160
        assert n_params(FPN(stage_channels(50), 64)) == 393_728
        assert n_params(MFC(64)) == 708_296
        assert n_params(MultiScaleBlock(64)) == 296_448
        assert n_params(FCEncoder(64, 1, 1)) + n_params(FCDecoder(64, 1, 1)) == 38_431
        assert n_params(CCM(64, 64)) == 54_816


def test_emiff_b_and_r101_counts():
    b = summarize(resolve("paper", "emiff_b"))
    assert b["params_2d"] == 2 * (23_508_032 + 393_728)                   # 47.80 M
    assert b["params_2d_paper"] == b["params_2d"]                         # no DCN in EMIFF_B
    assert b["transmitted_shape"] == [1, 64, 136, 240]                    # P2 itself crosses the link
    b101 = summarize(resolve("paper", "emiff_b", depth=101))
    assert round(b101["params_2d"] / 1e6, 2) == 85.79
    e101 = summarize(resolve("paper", depth=101))
    assert round(e101["params_2d_paper"] / 1e6, 2) == 87.30


def test_single_side_variants_and_small_presets_keep_the_architecture(paper):
    veh = summarize(resolve("tiny", "veh_only"))
    assert veh["transmitted_shape"] is None and not any(r["module"].startswith("infra.") for r in veh["modules"])
    inf = summarize(resolve("tiny", "inf_only"))
    assert not any(r["module"] in ("vehicle.backbone", "vehicle.ccm") for r in inf["modules"])
    for preset in ("lite", "tiny"):
        s = summarize(resolve(preset))
        assert [r["module"] for r in s["modules"]] == [r["module"] for r in paper["modules"]]
        cfg = resolve(preset)
        W, H = cfg.image_size
        assert s["transmitted_shape"] == [1, 1, -(-H // 32) * 32 // 8, W // 8]   # c=1, stride 4 * SCR 4
        assert s["volume_shape"] == [1, cfg.channels, *cfg.n_voxels]


def test_cli_json_last_line(capsys):
    import json
    assert summary_main(["--preset", "tiny", "--image", "192x108", "--json"]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("params_total", "params_2d", "params_2d_paper", "transmitted_shape", "transmitted_bytes", "macs"):
        assert key in last
    assert last["transmitted_bytes"] == 4 * 16 * 24
    with pytest.raises(SystemExit):
        summary_main(["--image", "192by108"])


def test_backbone_frozen_parts_and_weight_loading(tmp_path):
    torch.manual_seed(0)
    r = ResNet(18).train()
    assert not any(m.training for m in r.modules() if isinstance(m, torch.nn.BatchNorm2d))   # norm_eval (docs/model.md#backbones-and-fpn)
    assert not any(p.requires_grad for p in list(r.conv1.parameters()) + list(r.layer1.parameters()))
    assert r.layer2[0].conv1.weight.requires_grad and not r.layer2[0].bn1.weight.requires_grad
    # a torchvision-format file (with the classifier) loads; the classifier is dropped
    src = ResNet(18)
    sd = {**src.state_dict(), "fc.weight": torch.zeros(1000, 512), "fc.bias": torch.zeros(1000)}
    torch.save(sd, tmp_path / "r18.pth")
    from emiff_core.model.backbone import load_backbone_weights
    load_backbone_weights(r, tmp_path / "r18.pth")
    assert torch.equal(r.layer4[1].conv2.weight, src.layer4[1].conv2.weight)
    assert not r.layer1[0].conv1.weight.requires_grad
    torch.save({k: v for k, v in sd.items() if not k.startswith("layer4")}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="missing"):
        load_backbone_weights(r, tmp_path / "bad.pth")


def test_fpn_p2_only_is_the_first_output():
    torch.manual_seed(0)
    fpn = FPN((8, 16, 32, 64), 4)
    feats = [torch.randn(1, c, 16 // 2 ** i, 24 // 2 ** i) for i, c in enumerate((8, 16, 32, 64))]
    outs = fpn(feats)
    assert [tuple(o.shape) for o in outs] == [(1, 4, 16, 24), (1, 4, 8, 12), (1, 4, 4, 6), (1, 4, 2, 3)]
    torch.testing.assert_close(fpn(feats, p2_only=True), outs[0])
    # nearest top-down: P5's lateral reaches P4 unchanged in each 2x2 block
    lat = fpn._top_down(feats)
    up = lat[3].repeat_interleave(2, 2).repeat_interleave(2, 3)
    torch.testing.assert_close(lat[2], fpn.lateral_convs[2](feats[2]) + up)
