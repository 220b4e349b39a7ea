"""The ablation variants and module switches: parameter counts at `paper` (meta device) against the sums of
the official modules' counts (docs/experiments.md), and what each switch does to a tiny model's forward."""
import json
from dataclasses import replace

import pytest
import torch

from emiff_core.model.config import VARIANT_SWITCHES, ModelConfig, resolve
from emiff_core.model.detector import EmiffDetector
from emiff_core.model.summary import example_batch, summarize
from emiff_cli.model_cmd import main as summary_main
from emiff_core.model.vehicle_half import VehicleHalf

# official per-module counts (Bosszhe/EMIFF modules, counted by hand from their layers)
R50, FPN64, MFC64, MSB, FC, CCM64 = 23_508_032, 393_728, 708_296, 296_448, 38_431, 54_816
NECK3D, HEAD = 7_523_328, 5_140
BASE = 2 * (R50 + FPN64)                                   # two R50 + FPN, P2 only: VICFuser_Voxel
OFFICIAL_2D = {
    "emiff_b": BASE,                                       # VICFuser_Voxel
    "emiff_ccm": BASE + 2 * MFC64 + CCM64,                 # VICFuser_Voxel_MS_CCM
    "emiff_mca": BASE + 2 * MFC64 + MSB,                   # VICFuser_Voxel_MSCA
    "emiff_mca_ccm": BASE + 2 * MFC64 + MSB + CCM64,       # full model without FC
    "emiff": BASE + 2 * MFC64 + MSB + CCM64 + FC,          # VICFuser_Voxel_MSCA_C_CCM: 49,609,807
    "emiff_bev": BASE + 2 * MFC64 + MSB + CCM64 + FC,      # VICFuser_BEV_MSCA_C_CCM (2D part as emiff)
}


@pytest.mark.parametrize("variant", sorted(OFFICIAL_2D))
def test_paper_parameter_counts_per_ablation_row(variant):
    s = summarize(resolve("paper", variant))
    assert s["params_2d"] == OFFICIAL_2D[variant]
    n_necks = 2 if variant == "emiff_bev" else 1
    assert s["params_total"] == OFFICIAL_2D[variant] + n_necks * NECK3D + HEAD
    assert s["volume_shape"] == [1, 64, 248, 288, 12]
    with_fc = VARIANT_SWITCHES[variant]["fc"]
    assert s["transmitted_shape"] == ([1, 1, 68, 120] if with_fc else [1, 64, 136, 240])


def test_paper_rows_match_the_paper_counting():
    assert summarize(resolve("paper"))["params_2d"] == 49_609_807
    assert round(summarize(resolve("paper", "emiff_b"))["params_2d"] / 1e6, 2) == 47.80   # paper: 47.82 M
    assert round(summarize(resolve("paper"))["params_2d_paper"] / 1e6, 2) == 49.31        # paper: 49.32 M


def test_switch_overrides_change_only_their_module():
    full = summarize(resolve("paper"))["params_2d"]
    assert summarize(resolve("paper", ccm=False))["params_2d"] == full - CCM64
    assert summarize(resolve("paper", fc=False))["params_2d"] == full - FC
    # mfc off: no MFC on either side and no multi-scale rebuild; MFS has no parameters of its own
    assert summarize(resolve("paper", mfc=False, mfs=False))["params_2d"] == full - 2 * MFC64 - MSB
    assert summarize(resolve("paper", mfs=False))["params_2d"] == full
    # the other reading of "+CCM": the baseline with CCM
    assert summarize(resolve("paper", "emiff_b", ccm=True))["params_2d"] == BASE + CCM64


def test_bad_switch_combinations_are_one_line_errors():
    with pytest.raises(ValueError, match="infra_scales 'fpn'.*fc=false"):
        resolve("paper", infra_scales="fpn")
    with pytest.raises(ValueError, match="ccm needs both cameras"):
        resolve("paper", "veh_only", ccm=True)
    with pytest.raises(ValueError, match="variant 'nope'"):
        resolve("paper", "nope")


def test_old_checkpoint_config_gets_its_variants_switches():
    d = resolve("tiny", "emiff_b").to_dict()
    for k in ("fc", "mfc", "mfs", "ccm", "infra_scales", "bev_fusion"):
        d.pop(k)
    cfg = ModelConfig.from_dict(d)
    assert (cfg.fc, cfg.mfc, cfg.ccm) == (False, False, False)
    d["variant"] = "emiff"
    assert ModelConfig.from_dict(d).ccm


def test_paper_preset_is_the_official_fusion():
    assert not resolve("paper").mask_aware_fusion and resolve("paper").infra_dropout == 0
    fb = resolve("paper_fallback")
    assert fb.mask_aware_fusion and fb.infra_dropout == 0.1
    assert resolve("lite").mask_aware_fusion and resolve("lite").infra_dropout == 0.1   # what the shipped model used


# -- compression at any CCR / SCR
@pytest.mark.parametrize("scr,pad,shape", [(1, 32, [1, 1, 136, 240]), (16, 32, [1, 1, 34, 60]),
                                           (64, 32, [1, 1, 17, 30]), (256, 64, [1, 1, 9, 15])])
def test_paper_scr_sweep_pads_as_needed(scr, pad, shape):
    s = summarize(resolve("paper", scr=scr))
    assert s["pad_divisor"] == pad and s["transmitted_shape"] == shape
    assert s["transmitted_bytes"] == 4 * shape[2] * shape[3]        # SCR 256: 540 B, the c64s4 config's


def test_explicit_pad_divisor_too_small_is_a_clear_error():
    with pytest.raises(ValueError, match="scr 256 needs a multiple of 64"):
        resolve("paper", scr=256, pad_divisor=32)


def test_scr_256_runs_forward_and_backward_at_tiny():
    torch.manual_seed(0)
    cfg = resolve("tiny", scr=256, ccr=4)
    model = EmiffDetector(cfg).train()
    batch = example_batch(cfg, B=1, seed=0)
    f_T = model.infra(batch.inf_img)
    assert batch.inf_img.shape[-2:] == (128, 192) and f_T.shape == (1, 4, 2, 3)
    out = model(batch)
    loss = model.loss(out, [torch.tensor([[20.0, 0.0, -1.0, 3.9, 1.6, 1.56, 0.0]])])
    sum(loss.values()).backward()
    assert model.infra.encoder.channel[0].weight.grad.abs().sum() > 0


def test_model_cli_takes_set_like_train(capsys):
    assert summary_main(["--preset", "paper", "--set", "scr=256", "--json"]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["transmitted_bytes"] == 540 and last["scr"] == 256
    assert summary_main(["--preset", "paper", "--set", "scr=256", "--set", "pad_divisor=32"]) == 2
    assert "needs a multiple of 64" in capsys.readouterr().err
    assert summary_main(["--variant", "emiff_mca", "--set", "bogus=1"]) == 2


# -- each switch in a real forward (tiny preset)
def _run(cfg, seed=0):
    torch.manual_seed(seed)
    model = EmiffDetector(cfg).eval()
    return model, example_batch(cfg, B=2, seed=1)


def test_mfs_off_is_the_mean_over_scales():
    model, batch = _run(resolve("tiny", "emiff_mca"))
    veh = model.vehicle
    with torch.no_grad():
        f_T = model.infra(batch.inf_img)
        f_veh = veh.vehicle_feature(batch.veh_img)
        hats = veh.mfc_i(veh.ms_block(f_T))
        att = veh.infra_feature(f_T, f_veh)
        no_mfs = VehicleHalf(replace(veh.cfg, mfs=False)).eval()   # same weights, attention switched off
        no_mfs.load_state_dict(veh.state_dict())
        mean = no_mfs.infra_feature(f_T, f_veh)
    torch.testing.assert_close(mean, torch.stack(hats, 0).mean(0))
    assert (att - mean).abs().max() > 0


def test_emiff_ccm_sends_the_mfc_mean_from_the_infra_side():
    model, batch = _run(resolve("tiny", "emiff_ccm"))
    assert model.infra.mfc is not None and model.vehicle.mfc_i is None and model.vehicle.ms_block is None
    with torch.no_grad():
        f_T = model.infra(batch.inf_img)
        levels = model.infra.neck(model.infra.backbone(batch.inf_img))
        ref = torch.stack(model.infra.mfc(levels), 0).mean(0)
    torch.testing.assert_close(f_T, ref)
    assert f_T.shape[1] == 16                                  # C channels at stride 4, no FC


@pytest.mark.parametrize("variant", ["emiff_b", "emiff_ccm", "emiff_mca", "emiff_mca_ccm", "emiff_bev"])
def test_every_variant_runs_and_the_halves_agree(variant):
    model, batch = _run(resolve("tiny", variant))
    with torch.no_grad():
        out = model(batch)
        again = model.vehicle(batch.veh_img, batch.veh, model.infra(batch.inf_img), batch.inf)
    assert out.cls.shape[0] == 2 and torch.equal(out.cls, again.cls)
    assert (model.vehicle.ccm is not None) == VARIANT_SWITCHES[variant]["ccm"]


def test_bev_fusion_averages_the_two_bev_maps():
    cfg = resolve("tiny", "emiff_bev", mask_aware_fusion=False)
    model, batch = _run(cfg)
    veh = model.vehicle
    from emiff_core.model.voxel import sample_view
    with torch.no_grad():
        f_veh, f_inf = veh.features(batch.veh_img, batch.veh, model.infra(batch.inf_img), batch.inf)
        bev = veh.fuse(f_veh, batch.veh, f_inf, batch.inf, None)
        ref = (veh.neck3d(sample_view(f_veh, batch.veh, cfg)[0]) + veh.neck3d_i(sample_view(f_inf, batch.inf, cfg)[0])) / 2
        alone = veh.fuse(f_veh, batch.veh, None, None, None)
    torch.testing.assert_close(bev, ref)
    torch.testing.assert_close(alone, veh.neck3d(sample_view(f_veh, batch.veh, cfg)[0]) / 2)
    assert list(bev.shape) == [2, cfg.neck_channels, cfg.n_voxels[1], cfg.n_voxels[0]]
