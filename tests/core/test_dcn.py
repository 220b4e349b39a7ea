"""DCNv1 (emiff_core/model/dcn.py) against a naive reference: explicit bilinear gathers in Python loops."""
import math

import pytest
import torch
import torch.nn.functional as F

from emiff_core.model.dcn import DeformConv2d, DeformConvBlock, deform_conv2d


def _bilinear(x: torch.Tensor, b: int, y: torch.Tensor, xx: torch.Tensor) -> torch.Tensor:
    """x[b, :, y, xx] by bilinear interpolation, out-of-image corners count as zero (mmcv's rule)."""
    C, H, W = x.shape[1:]
    out = x.new_zeros(C)
    if not (y > -1 and xx > -1 and y < H and xx < W):
        return out
    y0, x0 = math.floor(y.item()), math.floor(xx.item())
    ly, lx = y - y0, xx - x0
    for yc, wy in ((y0, 1 - ly), (y0 + 1, ly)):
        for xc, wx in ((x0, 1 - lx), (x0 + 1, lx)):
            if 0 <= yc < H and 0 <= xc < W:
                out = out + wy * wx * x[b, :, yc, xc]
    return out


def naive_deform_conv(x, offset, weight, stride=1, padding=1, dilation=1):
    B, C, H, W = x.shape
    Co, _, kh, kw = weight.shape
    Ho, Wo = offset.shape[2:]
    rows = []
    for b in range(B):
        for ho in range(Ho):
            for wo in range(Wo):
                cols = []
                for i in range(kh):
                    for j in range(kw):
                        k = i * kw + j
                        y = ho * stride - padding + i * dilation + offset[b, 2 * k, ho, wo]
                        xx = wo * stride - padding + j * dilation + offset[b, 2 * k + 1, ho, wo]
                        cols.append(_bilinear(x, b, y, xx))          # (C,)
                col = torch.stack(cols, dim=1)                       # (C, K)
                rows.append((weight.reshape(Co, C, kh * kw) * col).sum(dim=(1, 2)))   # (Co,)
    return torch.stack(rows).reshape(B, Ho, Wo, Co).permute(0, 3, 1, 2)


def _case(stride, padding, dilation, seed):
    g = torch.Generator().manual_seed(seed)
    B, C, Co, H, W = 2, 3, 4, 5, 6
    x = torch.randn(B, C, H, W, generator=g, dtype=torch.float64)
    w = torch.randn(Co, C, 3, 3, generator=g, dtype=torch.float64)
    Ho = (H + 2 * padding - 2 * dilation - 1) // stride + 1
    Wo = (W + 2 * padding - 2 * dilation - 1) // stride + 1
    # non-zero offsets, up to +-2.5 px: fractional positions, some corners and taps fall outside the image
    off = (torch.rand(B, 18, Ho, Wo, generator=g, dtype=torch.float64) - 0.5) * 5
    return x, off, w


def _grads(fn, x, off, w, seed):
    x, off, w = (t.clone().requires_grad_(True) for t in (x, off, w))
    y = fn(x, off, w)
    g = torch.randn(y.shape, generator=torch.Generator().manual_seed(seed), dtype=y.dtype)
    (y * g).sum().backward()
    return y.detach(), x.grad, off.grad, w.grad


def test_dcn_matches_naive_forward_and_gradients():
    for stride, padding, dilation, seed in ((1, 1, 1, 0), (2, 2, 2, 1)):
        x, off, w = _case(stride, padding, dilation, seed)
        fast = _grads(lambda a, o, k: deform_conv2d(a, o, k, stride, padding, dilation), x, off, w, seed)
        ref = _grads(lambda a, o, k: naive_deform_conv(a, o, k, stride, padding, dilation), x, off, w, seed)
        assert fast[2].abs().sum() > 0                   # offsets do receive a gradient
        for name, a, b in zip(("out", "d_input", "d_offset", "d_weight"), fast, ref):
            assert a.shape == b.shape, name
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9, msg=name)


def test_zero_offsets_are_a_plain_conv_and_offset_conv_starts_at_zero():
    torch.manual_seed(0)
    m = DeformConv2d(3, 5)
    assert m.conv_offset.weight.abs().sum() == 0 and m.conv_offset.bias.abs().sum() == 0
    x = torch.randn(2, 3, 7, 9)
    torch.testing.assert_close(m(x), F.conv2d(x, m.weight, padding=1), rtol=1e-5, atol=1e-5)


def test_block_has_no_dcn_bias_and_paper_param_count():
    blk = DeformConvBlock(64)
    assert not hasattr(blk.dcn, "bias")
    # docs/model.md#parameter-counts: weight 36,864 + offset conv 10,386 + BN 128
    assert sum(p.numel() for p in blk.parameters()) == 36864 + 10386 + 128


def test_bad_offset_shape_is_one_clear_error():
    x, w = torch.zeros(1, 2, 4, 4), torch.zeros(3, 2, 3, 3)
    with pytest.raises(ValueError, match=r"\(1, 18, 4, 4\)"):
        deform_conv2d(x, torch.zeros(1, 18, 3, 3), w)


def test_offset_magnitudes_reads_what_each_dcn_samples():
    """offset_magnitudes (what bench/dcn_offsets.py prints): zero-initialised offsets read 0 px; a bias of 2.5 on
    one DCN's offset conv reads 2.5 px there (and only there), with that DCN's input map size."""
    from emiff_core.model.dcn import offset_magnitudes

    from emiff_core.model.mca import MFC
    torch.manual_seed(0)
    mfc = MFC(8).eval()
    feats = [torch.randn(1, 8, 16 >> l, 24 >> l) for l in range(4)]
    stats = offset_magnitudes(mfc, lambda: mfc(feats))
    assert sorted(stats) == [f"dcn.{l}.dcn" for l in range(4)]
    assert all(mean == 0.0 and mx == 0.0 for mean, mx, _ in stats.values())
    assert [hw for _, _, hw in stats.values()] == [(16, 24), (8, 12), (4, 6), (2, 3)]
    with torch.no_grad():
        mfc.dcn[2].dcn.conv_offset.bias.fill_(-2.5)
    stats = offset_magnitudes(mfc, lambda: mfc(feats))
    assert stats["dcn.2.dcn"][:2] == pytest.approx((2.5, 2.5))
    assert stats["dcn.1.dcn"][:2] == (0.0, 0.0)
