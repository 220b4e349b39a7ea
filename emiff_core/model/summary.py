"""`emiff model --preset P --variant V [--image WxH] [--json]`: shapes, parameters, MACs, transmitted bytes.

Runs on the meta device: no weights are allocated and nothing is computed, so the paper preset at
960x540 costs nothing. MACs are counted analytically by forward hooks on the leaf modules:
Conv2d/Conv3d = out elements x (C_in/groups) x kernel volume, ConvTranspose2d = in elements x C_out x
kernel area, Linear = out elements x in features, BatchNorm = one multiply-add per element,
DeformConv2d = out elements x C_in x k*k (the weight contraction; its offset conv is a Conv2d and
counted as such). Not counted: grid_sample (DCN bilinear taps, voxel point sampling), pooling,
upsampling, additions, activations, the head's decoding and NMS.

params_2d is the image part (both backbones and FPNs, FC, multi-scale block, MFC, CCM: everything but
the 3D neck and head); params_2d_paper is the paper's way of counting it, without the DCN main
weights, which mmcv's counter skips (docs/model.md#parameter-counts).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from msg_codec.quantize import WireSetting

from .config import SWITCHES, ModelConfig
from .dcn import DeformConv2d
from .detector import EmiffDetector, PairBatch
from .views import ViewBatch

STORED_WH = (1920, 1080)   # DAIR-V2X-C image size; image_size is the keep-ratio resize target (docs/model.md#input-and-schedule)


def input_geometry(cfg: ModelConfig, stored_wh: tuple[int, int] = STORED_WH
                   ) -> tuple[float, tuple[int, int], tuple[int, int]]:
    """-> (scale, resized (w, h), padded (H_pad, W_pad)) for a stored image of stored_wh (docs/model.md#input-and-schedule test resize)."""
    W, H = cfg.image_size
    s = min(W / stored_wh[0], H / stored_wh[1])
    w, h = int(stored_wh[0] * s + 0.5), int(stored_wh[1] * s + 0.5)
    d = cfg.pad_divisor
    return s, (w, h), (math.ceil(h / d) * d, math.ceil(w / d) * d)


def _look_at(eye: tuple[float, float, float], target: tuple[float, float, float]) -> Tensor:
    """(4, 4) vehicle_lidar -> camera optical frame (x right, y down, z forward) for a camera at eye."""
    eye_t, tgt = torch.tensor(eye, dtype=torch.float64), torch.tensor(target, dtype=torch.float64)
    z = (tgt - eye_t) / (tgt - eye_t).norm()
    x = torch.linalg.cross(z, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    x = x / x.norm()
    R = torch.stack((x, torch.linalg.cross(z, x), z))        # rows: camera axes in lidar coordinates
    E = torch.eye(4, dtype=torch.float64)
    E[:3, :3], E[:3, 3] = R, -R @ eye_t
    return E.float()


def example_views(cfg: ModelConfig, B: int = 1, device: str | torch.device = "cpu") -> tuple[ViewBatch, ViewBatch]:
    """A plausible camera pair: the vehicle camera at the LiDAR looking ahead, the infrastructure camera
    on a 6 m pole 40 m ahead looking back at the road. DAIR-like K for the stored 1920x1080 image."""
    s, (w, _), pad_hw = input_geometry(cfg)
    K = torch.tensor([[1100.0, 0.0, 960.0], [0.0, 1100.0, 540.0], [0.0, 0.0, 1.0]])

    def view(E: Tensor) -> ViewBatch:
        return ViewBatch(K=K.repeat(B, 1, 1), E=E.repeat(B, 1, 1), scale=torch.full((B, 2), s),
                         flip=torch.zeros(B, dtype=torch.bool), img_w=torch.full((B,), float(w)),
                         pad_hw=pad_hw).to(device)

    return view(_look_at((0.0, 0.0, 0.0), (20.0, 0.0, -1.0))), view(_look_at((45.0, 8.0, 6.0), (20.0, 0.0, -1.5)))


def example_batch(cfg: ModelConfig, B: int = 1, device: str | torch.device = "cpu", seed: int = 0) -> PairBatch:
    """Random normalised images (B, 3, H_pad, W_pad) for both sides and example_views."""
    H_pad, W_pad = input_geometry(cfg)[2]
    g = torch.Generator().manual_seed(seed)
    imgs = [torch.randn(B, 3, H_pad, W_pad, generator=g) if str(device) != "meta" else
            torch.empty(B, 3, H_pad, W_pad, device="meta") for _ in range(2)]
    v, i = example_views(cfg, B, device)
    return PairBatch(imgs[0].to(device), imgs[1].to(device), v, i)


def leaf_macs(m: nn.Module, inp: tuple, out) -> int:
    """Analytic MACs of one leaf module call (see the module docstring); 0 for anything else."""
    if isinstance(m, DeformConv2d):
        return out.numel() * m.weight.shape[1] * m.weight[0, 0].numel()
    if isinstance(m, (nn.Conv2d, nn.Conv3d)):
        return out.numel() * (m.in_channels // m.groups) * math.prod(m.kernel_size)
    if isinstance(m, nn.ConvTranspose2d):
        return inp[0].numel() * (m.out_channels // m.groups) * math.prod(m.kernel_size)
    if isinstance(m, nn.Linear):
        return out.numel() * m.in_features
    if isinstance(m, nn.modules.batchnorm._BatchNorm):
        return out.numel()
    return 0


def _shape(x) -> str:
    if isinstance(x, Tensor):
        return str(list(x.shape))
    if isinstance(x, (list, tuple)):
        return " ".join(_shape(t) for t in x)
    if hasattr(x, "__dataclass_fields__"):
        return " ".join(f"{k}{_shape(getattr(x, k))}" for k in x.__dataclass_fields__)
    return type(x).__name__


def _params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def summarize(cfg: ModelConfig) -> dict:
    """Build the model on the meta device, run one frame (B=1), and collect the numbers."""
    with torch.device("meta"):
        model = EmiffDetector(cfg).eval()
    tops = [(f"{half}.{n}", m) for half in ("infra", "vehicle") if getattr(model, half) is not None
            for n, m in getattr(model, half).named_children()]
    rows = {name: {"module": name, "shape": "", "params": _params(m), "macs": 0} for name, m in tops}
    order, hooks, extra = [], [], {}

    # a forward hook must return None (a returned value would replace the module's output)
    def on_top(name: str):
        def hook(m, i, o) -> None:
            rows[name]["shape"] = _shape(o)
            order.append(name)
        return hook

    def on_leaf(name: str):
        def hook(m, i, o) -> None:
            rows[name]["macs"] += leaf_macs(m, i, o)
        return hook

    def keep(key: str, pre: bool):
        def hook(m, i, o=None) -> None:
            extra[key] = i[0] if pre else o
        return hook

    for name, top in tops:
        hooks.append(top.register_forward_hook(on_top(name)))
        hooks += [leaf.register_forward_hook(on_leaf(name)) for leaf in top.modules()]
    if model.infra is not None:
        hooks.append(model.infra.register_forward_hook(keep("f_T", pre=False)))
    hooks.append(model.vehicle.neck3d.register_forward_pre_hook(keep("V", pre=True)))   # (BEV: the vehicle's)
    with torch.no_grad():
        model(example_batch(cfg, 1, "meta"))
    for h in hooks:
        h.remove()
    in_3d = ("vehicle.neck3d", "vehicle.neck3d_i", "vehicle.head")
    dcn_w = sum(m.weight.numel() for m in model.modules() if isinstance(m, DeformConv2d))
    p_total = _params(model)
    p_2d = p_total - sum(rows[n]["params"] for n in in_3d if n in rows)
    f_T = extra.get("f_T")
    ordered = [rows[n] for n in dict.fromkeys(order)] + [r for n, r in rows.items() if n not in order]
    return {
        "preset": cfg.preset, "variant": cfg.variant, "switches": {k: getattr(cfg, k) for k in SWITCHES},
        "ccr": cfg.ccr, "scr": cfg.scr, "pad_divisor": cfg.pad_divisor, "image_wh": list(cfg.image_size),
        "padded_hw": list(input_geometry(cfg)[2]),
        "params_total": p_total, "params_2d": p_2d, "params_2d_paper": p_2d - dcn_w,
        "transmitted_shape": list(f_T.shape) if f_T is not None else None,
        "transmitted_bytes": WireSetting().tensor_bytes(tuple(f_T.shape)) if f_T is not None else 0,   # fp32
        "volume_shape": list(extra["V"].shape), "macs_total": sum(r["macs"] for r in rows.values()),
        "macs_2d": sum(r["macs"] for n, r in rows.items() if n not in in_3d),
        "macs": {r["module"]: r["macs"] for r in ordered}, "modules": ordered,
    }


def format_table(s: dict) -> str:
    on = [k for k, v in s["switches"].items() if v is True] + [f"infra_scales={s['switches']['infra_scales']}"]
    lines = [f"EMIFF preset {s['preset']}, variant {s['variant']} ({', '.join(on)}), image {s['image_wh'][0]}x{s['image_wh'][1]} "
             f"(padded {s['padded_hw'][1]}x{s['padded_hw'][0]}), batch 1, meta device",
             "", "| module | output shape | params | GMACs |", "|---|---|---:|---:|"]
    lines += [f"| {r['module']} | {r['shape']} | {r['params']:,} | {r['macs'] / 1e9:.3f} |" for r in s["modules"]]
    lines += ["", f"voxel volume V (fused): {s['volume_shape']}",
              f"params: total {s['params_total']:,}; 2D part {s['params_2d']:,} "
              f"({s['params_2d'] / 1e6:.2f} M); paper's way (no DCN main weights) {s['params_2d_paper'] / 1e6:.2f} M",
              f"MACs: total {s['macs_total'] / 1e9:.2f} G; 2D part {s['macs_2d'] / 1e9:.2f} G "
              "(conv/linear/deform/BN; grid_sample, pooling, upsampling not counted)",
              f"transmitted f_T: {s['transmitted_shape']} = {s['transmitted_bytes']:,} B as fp32"]
    return "\n".join(lines)
