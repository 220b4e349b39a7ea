"""The exact fast inference path: the same numbers as eager (boxes, scores within 1e-4), less time.

`accelerate(half, FastOptions())` returns an eval-mode copy of an InfraHalf or a VehicleHalf with:
  1. fold_bn: every Conv followed by an eval-mode BatchNorm becomes one conv (w' = w·γ/σ, b' = (b-μ)·γ/σ+β);
  2. fold_neck: the 3D neck's convs over thin z (lite: all but the first block) as 2D convs over the
     volume with z folded into the channels, the same sums (neck_fold.py);
  3. channels_last: 2D convs in NHWC and the 3D neck in NDHWC (oneDNN's native layouts), inputs converted
     by a pre-hook; results are laid out differently, not computed differently;
  4. jit: the conv-heavy modules (infrastructure: the whole half; vehicle: backbone, FPN, FC decoder,
     multi-scale block, 3D neck, and the MFCs' up-convs and DCN offset convs) traced and frozen per input shape, so oneDNN Graph can fuse conv+bias+add+ReLU. A module
     sees one input shape per camera, so a trace is made once (at warm-up) and reused. The vehicle half
     as a whole does not trace (ViewBatch inputs, data-dependent NMS), hence per module. CPU only (not
     tried on CUDA, where steps 1-3 apply);
  5. bf16 (off by default, NOT exact): the conv-heavy modules in bf16 (emiff_core/model/bf16.py), except
     the Conv3d case whose oneDNN bf16 kernel is wrong (GuardedConv3d). Geometry stays float32 anyway
     (voxel.py, head.py run with autocast off). These modules are then not traced.
Each step's speed-up and max difference: bench/bench_model.py --fast. Offline inference (`emiff eval
--checkpoint`, infer.py) and both nodes call this same function.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn.utils.fusion import fuse_conv_bn_eval
from torch.utils._pytree import tree_flatten, tree_unflatten

from .neck_fold import FoldedNeck

_CONVS = (nn.Conv2d, nn.Conv3d)
_BNS = (nn.BatchNorm2d, nn.BatchNorm3d)


@dataclass(frozen=True)
class FastOptions:
    fold_bn: bool = True
    fold_neck: bool = True    # the 3D neck's thin-z convs as 2D convs (neck_fold.py); needs fold_bn
    channels_last: bool = True
    jit: bool = True
    bf16: bool = False        # not exact: changes AP (docs/realtime.md); never on by default


EAGER = FastOptions(fold_bn=False, fold_neck=False, channels_last=False, jit=False)


def _fuse(conv: nn.Module, bn: nn.Module) -> nn.Module:
    return fuse_conv_bn_eval(conv, bn, transpose=isinstance(conv, nn.ConvTranspose2d))


def fold_bn(module: nn.Module) -> int:
    """Fold eval BatchNorms into the conv before them, in place: Sequential neighbours (conv, bn) and the
    attribute pairs convK / bnK of ResNet blocks and stem. -> how many were folded."""
    n = 0
    for child in module.children():
        n += fold_bn(child)
    if isinstance(module, nn.Sequential):
        for i in range(len(module) - 1):
            if isinstance(module[i], _CONVS + (nn.ConvTranspose2d,)) and isinstance(module[i + 1], _BNS):
                module[i], module[i + 1] = _fuse(module[i], module[i + 1]), nn.Identity()
                n += 1
    for k in ("1", "2", "3"):
        conv, bn = getattr(module, f"conv{k}", None), getattr(module, f"bn{k}", None)
        if isinstance(conv, _CONVS) and isinstance(bn, _BNS):
            setattr(module, f"conv{k}", _fuse(conv, bn))
            setattr(module, f"bn{k}", nn.Identity())
            n += 1
    return n


def _to_layout(fmt: torch.memory_format, ndim: int):
    """A forward pre-hook putting the module's ndim-dimensional tensor arguments in memory format fmt."""
    def hook(_mod, args):
        return tuple(a.contiguous(memory_format=fmt) if isinstance(a, Tensor) and a.dim() == ndim else a
                     for a in args)
    return hook


def use_channels_last(module: nn.Module, dims: int) -> None:
    """Weights of module's convs and its tensor inputs in channels_last (dims 2) or channels_last_3d (dims 3)."""
    fmt = torch.channels_last if dims == 2 else torch.channels_last_3d
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d) if dims == 2 else nn.Conv3d):
            m.weight.data = m.weight.data.contiguous(memory_format=fmt)
    module.register_forward_pre_hook(_to_layout(fmt, dims + 2))


class _Flat(nn.Module):
    """module(*args, **kwargs) with the tensors of args given flat (what torch.jit.trace takes)."""

    def __init__(self, module: nn.Module, spec, kwargs: dict):
        super().__init__()
        self.module, self.spec, self.kwargs = module, spec, kwargs

    def forward(self, *flat: Tensor):
        return self.module(*tree_unflatten(list(flat), self.spec), **self.kwargs)


class Traced(nn.Module):
    """A module traced and frozen once per (input shapes, dtypes, kwargs); the eager module otherwise unused.

    Inputs may be tensors, lists and tuples of tensors (FPN takes a list); outputs come back as the
    module returns them, lists as lists."""

    def __init__(self, module: nn.Module):
        super().__init__()
        self.eager = module
        self.cache: dict = {}

    def forward(self, *args, **kwargs):
        flat, spec = tree_flatten(args)
        key = (str(spec), tuple((tuple(t.shape), t.dtype, t.device) for t in flat), tuple(sorted(kwargs.items())))
        fn = self.cache.get(key)
        if fn is None:
            fn = self.cache[key] = _trace(_Flat(self.eager, spec, kwargs), flat)
        out = fn(*flat)
        return list(out) if isinstance(out, tuple) else out    # FPN / ResNet return lists


def _trace(module: nn.Module, flat: list[Tensor]):
    import warnings
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")      # TracerWarning on shape checks: each trace is for one shape
        fn = torch.jit.freeze(torch.jit.trace(module.eval(), tuple(flat), strict=False, check_trace=False))
        for _ in range(2):                   # the profiling executor optimises after its first runs
            fn(*flat)
    return fn


# which children of each half are traced
_JIT = {"InfraHalf": None,                                          # None: the whole half
        "VehicleHalf": ("backbone", "neck", "decoder", "ms_block", "neck3d", "neck3d_i")}   # neck3d_i: EMIFF_BEV


def accelerate(half: nn.Module, opts: FastOptions = FastOptions()) -> nn.Module:
    """An accelerated eval-mode copy of an InfraHalf or VehicleHalf (the argument is left as it is)."""
    kind = type(half).__name__
    if kind not in _JIT:
        raise ValueError(f"accelerate: expected an InfraHalf or a VehicleHalf, got {kind}")
    half = copy.deepcopy(half).eval()
    if opts.fold_bn:
        fold_bn(half)
    folded = opts.fold_neck and opts.fold_bn
    if opts.fold_neck and not opts.fold_bn:
        raise ValueError("FastOptions: fold_neck needs fold_bn")
    for name in ("neck3d", "neck3d_i") if folded else ():
        if getattr(half, name, None) is not None:
            setattr(half, name, FoldedNeck(getattr(half, name), channels_last=opts.channels_last))
    if opts.channels_last:
        for name, child in half.named_children():
            if name in ("neck3d", "neck3d_i"):
                if not folded:
                    use_channels_last(child, 3)
            elif name in ("backbone", "neck", "encoder", "decoder", "mfc_v", "mfc_i", "ms_block"):
                use_channels_last(child, 2)
    skip: tuple[str, ...] = ()
    if opts.bf16:
        from emiff_core.model.bf16 import BF16_MODULES, use_bf16
        use_bf16(half)
        skip = BF16_MODULES     # oneDNN Graph rejects these bf16 graphs ("could not add op"): they stay eager
    on_cpu = next(half.parameters()).device.type == "cpu"
    if opts.jit and on_cpu:      # oneDNN Graph is a CPU backend; on CUDA the path is fold_bn + channels_last
        torch.jit.enable_onednn_fusion(True)
        names = _JIT[kind]
        if names is None and getattr(half, "mfc", None) is not None:   # infra_scales "fpn" (emiff_ccm): its MFC's
            names = ("backbone", "neck", "encoder")                          # DCNs do not trace (skip applies below)
        elif names is None and opts.bf16:
            names = ("encoder",)
        if names is None:
            whole = Traced(half)
            whole.cfg = half.cfg
            return whole
        for name in names:
            child = getattr(half, name, None)
            if child is not None and name not in skip:
                setattr(half, name, Traced(child))
        for name in ("mfc_v", "mfc_i", "mfc"):   # an MFC does not trace whole (its DCNs); its plain convs do
            mfc = getattr(half, name, None)
            if mfc is not None:
                for l in range(len(mfc.upconv)):
                    mfc.upconv[l] = Traced(mfc.upconv[l])
                    mfc.dcn[l].dcn.conv_offset = Traced(mfc.dcn[l].dcn.conv_offset)
    return half
