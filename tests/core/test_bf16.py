"""The optional bf16 mode: the guard around oneDNN's wrong bf16 Conv3d case, and the mode as a whole
staying close to fp32 (it is not exact, so no 1e-4 claim here)."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from emiff_core.model.accelerate import FastOptions, accelerate
from emiff_core.model.bf16 import GuardedConv3d, bf16_conv3d_is_wrong
from emiff_core.model.config import resolve
from emiff_core.model.neck3d import ImVoxelNeck
from emiff_core.model.summary import example_batch
from emiff_core.model.vehicle_half import VehicleHalf


def conv_inputs(neck: nn.Module, x: torch.Tensor) -> list[tuple[nn.Conv3d, tuple]]:
    seen, hooks = [], [m.register_forward_pre_hook(lambda m, a: seen.append((m, tuple(a[0].shape))))
                       for m in neck.modules() if isinstance(m, nn.Conv3d)]
    with torch.no_grad():
        neck(x)
    for h in hooks:
        h.remove()
    return seen


@pytest.mark.parametrize("preset, flagged", [("lite", 1), ("tiny", 1), ("paper", 0)])
def test_the_failure_case_is_the_lite_necks_second_z_stride(preset, flagged):
    """z 4 -> 2 -> 1 (lite, tiny): the second stride-2 conv sees z = 2; paper z 12 -> 6 -> 3 never does."""
    cfg = resolve(preset)
    neck = ImVoxelNeck(8, 8, cfg.n_voxels[2])
    hits = [(m, s) for m, s in conv_inputs(neck, torch.randn(1, 8, 6, 5, cfg.n_voxels[2])) if bf16_conv3d_is_wrong(m, s)]
    assert len(hits) == flagged
    if flagged:
        assert hits[0][1][-1] == 2 and hits[0][0].stride == (1, 1, 2)


@pytest.mark.parametrize("z", [1, 2, 4])
def test_guarded_conv3d(z):
    """In the failure case (z <= 2, stride 2) the float32 copy runs: exactly the fp32 result (in bf16); else
    the bf16 conv runs and stays within bf16 rounding of fp32."""
    torch.manual_seed(z)
    conv = nn.Conv3d(8, 16, 3, stride=(1, 1, 2), padding=1, bias=False)
    x = torch.randn(1, 8, 10, 12, z).bfloat16()
    with torch.no_grad():
        ref = conv(x.float())                     # fp32 on the same (bf16-rounded) input
        got = GuardedConv3d(conv)(x)
    assert got.dtype == torch.bfloat16
    rel = float((got.float() - ref).norm() / ref.norm())
    if z <= 2:
        assert torch.equal(got, ref.to(torch.bfloat16))
    else:
        assert not torch.equal(got, ref.to(torch.bfloat16)) and rel < 1e-2


def test_bf16_vehicle_half_is_close_to_fp32_and_finite():
    torch.manual_seed(1)
    cfg = resolve("tiny")
    half = VehicleHalf(cfg).eval()
    b = example_batch(cfg, 1, seed=2)
    f_T = torch.randn(1, cfg.fc_channels, *[s // 8 for s in b.inf_img.shape[2:]])
    with torch.no_grad():
        ref = half(b.veh_img, b.veh, f_T, b.inf)
        out = accelerate(half, FastOptions(bf16=True))(b.veh_img, b.veh, f_T, b.inf)
    for k in ("cls", "reg", "dir"):
        a, r = getattr(out, k), getattr(ref, k)
        assert a.dtype == torch.float32 and torch.isfinite(a).all()
        assert float((a - r).norm() / r.norm()) < 2e-2, k
