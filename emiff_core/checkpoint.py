"""Checkpoints: `torch.save` of plain tensors plus the resolved config dict; loaded with weights_only=True.

Layout (docs/architecture.md#files):
  {"format": "emiff-checkpoint", "version": 1, "config": ModelConfig.to_dict(), "model": state_dict,
   "storage": "fp32" | "fp16", "extra": {...}}
`extra` holds what training needs to continue (optimizer, scheduler, step, RNG states, args) or nothing
for a shipped file. fp16 storage halves the shipped file; loading gives float32 tensors back.
"""
from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from emiff_core.errors import EmiffCoreError
from emiff_core.model.config import ModelConfig

FORMAT = "emiff-checkpoint"
VERSION = 1
# The embedded default that the demo and the nodes load (see checkpoints/MAKING.md).
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "lite_synthetic.pt"


class CheckpointError(EmiffCoreError):
    """A checkpoint file that is missing, unreadable or not in this format."""


def _unwrap(model: nn.Module) -> nn.Module:
    return model.module if hasattr(model, "module") else model  # DistributedDataParallel


def save_checkpoint(path, model: nn.Module, cfg: ModelConfig, extra: dict | None = None, half: bool = False) -> Path:
    """Write atomically (tmp file + rename) so a killed run never leaves a torn last.pt."""
    state = {k: v.detach().cpu() for k, v in _unwrap(model).state_dict().items()}
    if half:
        state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    blob = {"format": FORMAT, "version": VERSION, "config": cfg.to_dict(), "model": state,
            "storage": "fp16" if half else "fp32", "extra": extra or {}}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(path=None, map_location="cpu") -> tuple[ModelConfig, dict, dict]:
    """-> (cfg, state_dict with float32 floating tensors, extra). path None: the shipped default."""
    path = Path(path) if path is not None else DEFAULT_CHECKPOINT
    if not path.is_file():
        hint = " (the shipped default: see emiff_core/checkpoints/MAKING.md)" if path == DEFAULT_CHECKPOINT else ""
        raise CheckpointError(f"{path}: no such checkpoint file{hint}")
    try:
        blob = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises several types (UnpicklingError, RuntimeError, EOFError)
        raise CheckpointError(f"{path}: not a loadable torch file with weights_only=True ({type(e).__name__}: "
                              f"{str(e).splitlines()[0] if str(e) else ''})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an EMIFF checkpoint (expected format {FORMAT!r})")
    if blob.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {blob.get('version')}, this code reads {VERSION}")
    check_structure(path, blob)
    try:
        cfg = ModelConfig.from_dict(blob["config"])
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"{path}: config: {e}") from None
    check_config(path, cfg)
    state = {k: v.float() if v.is_floating_point() else v for k, v in blob["model"].items()}
    return cfg, state, blob.get("extra", {})


def check_structure(path, blob: dict) -> None:
    """config a dict, model a non-empty dict of named tensors (no NaN), storage and extra well-formed."""
    for key, kind in (("config", dict), ("model", dict)):
        if not isinstance(blob.get(key), kind):
            raise CheckpointError(f"{path}: field {key!r} is {type(blob.get(key)).__name__}, expected a dict "
                                  f"(was the file written by emiff_core.checkpoint.save_checkpoint?)")
    if not isinstance(blob.get("extra", {}), dict) or blob.get("storage", "fp32") not in ("fp32", "fp16"):
        raise CheckpointError(f"{path}: field 'extra' must be a dict and 'storage' 'fp32' or 'fp16'")
    state = blob["model"]
    if not state:
        raise CheckpointError(f"{path}: field 'model' holds no tensors")
    for k, v in state.items():
        if not isinstance(k, str) or not isinstance(v, torch.Tensor):
            raise CheckpointError(f"{path}: model entry {k!r} is {type(v).__name__}, expected a named tensor")
        # NaN only: fp16 storage turns a large BN running_var into inf (the shipped checkpoint has one), harmless
        if v.is_floating_point() and bool(torch.isnan(v).any()):
            raise CheckpointError(f"{path}: model tensor {k!r} holds NaN values")


def _ints(v, n: int | None = None) -> bool:
    vals = v if isinstance(v, (tuple, list)) else (v,)
    return (n is None or len(vals) == n) and all(isinstance(x, int) and not isinstance(x, bool) for x in vals)


def check_config(path, cfg: ModelConfig) -> None:
    """Ranges a model can be built and run with (an image_size of (0, 0) would build, then fail on the first
    frame): each failure is one line naming the config field and what was expected."""
    import math
    rules = [
        ("channels", _ints(cfg.channels) and 1 <= cfg.channels <= 4096 and cfg.channels // cfg.ccr >= 1,
         "an int in [1, 4096], at least ccr"),
        ("ccr", _ints(cfg.ccr) and cfg.ccr >= 1, "a positive int"),
        ("image_size", _ints(cfg.image_size, 2) and all(32 <= x <= 8192 for x in cfg.image_size),
         "two ints in [32, 8192]"),
        ("train_scales", len(cfg.train_scales) == 2 and all(_ints(s, 2) and all(32 <= x <= 8192 for x in s)
                                                             for s in cfg.train_scales), "two (w, h) pairs in [32, 8192]"),
        ("pad_divisor", _ints(cfg.pad_divisor) and 1 <= cfg.pad_divisor <= 1024, "an int in [1, 1024]"),
        ("n_voxels", _ints(cfg.n_voxels, 3) and all(1 <= x <= 2048 for x in cfg.n_voxels), "three ints in [1, 2048]"),
        ("neck_channels", _ints(cfg.neck_channels) and 1 <= cfg.neck_channels <= 4096, "an int in [1, 4096]"),
        ("ccm_mid_channels", _ints(cfg.ccm_mid_channels) and 1 <= cfg.ccm_mid_channels <= 4096, "an int in [1, 4096]"),
        ("point_cloud_range", len(cfg.point_cloud_range) == 6 and all(math.isfinite(x) for x in cfg.point_cloud_range)
         and all(cfg.point_cloud_range[i + 3] > cfg.point_cloud_range[i] for i in range(3)),
         "6 finite numbers (x0, y0, z0, x1, y1, z1) with x1 > x0, y1 > y0, z1 > z0"),
        ("anchor_size", len(cfg.anchor_size) == 3 and all(0 < x < 1e3 for x in cfg.anchor_size), "3 sizes in (0, 1000)"),
        ("anchor_rotations", len(cfg.anchor_rotations) >= 1 and all(math.isfinite(x) for x in cfg.anchor_rotations),
         "at least one finite angle"),
        ("nms_pre", _ints(cfg.nms_pre) and cfg.nms_pre >= 1, "a positive int"),
        ("max_num", _ints(cfg.max_num) and cfg.max_num >= 1, "a positive int"),
    ]
    rules += [(f, 0.0 <= getattr(cfg, f) <= 1.0, "a number in [0, 1]")
              for f in ("pos_iou_thr", "neg_iou_thr", "min_pos_iou", "score_thr", "nms_thr", "infra_dropout")]
    for name, ok, want in rules:
        if not ok:
            raise CheckpointError(f"{path}: config {name} {getattr(cfg, name)!r}: expected {want}")


def load_half_checkpoint(half_cls, checkpoint=None, preset: str = "", device: str = "cpu"):
    """Checkpoint (None = the shipped one) -> (cfg, half_cls(cfg) with its weights, eval mode, on `device`).

    For the two nodes, which each load one half of one training checkpoint (model/detector.py load_half).
    `preset` '' accepts the checkpoint's; otherwise it must match it, so that a wrong preset is one clear
    error and not a shape mismatch deep in load_state_dict. Every failure is one-line CheckpointError that
    names the parameter (checkpoint, preset, device).
    """
    from emiff_core.device import pick_device
    from emiff_core.model.detector import load_half
    name = checkpoint or "shipped default"
    try:
        cfg, state, _ = load_checkpoint(checkpoint or None)
    except CheckpointError as e:
        raise CheckpointError(f"parameter checkpoint: {e}") from None
    if preset and preset != cfg.preset:
        raise CheckpointError(f"parameter preset {preset!r} does not match the checkpoint's preset {cfg.preset!r} "
                              f"({name}); pass preset:={cfg.preset} or another checkpoint")
    try:
        dev = pick_device(device)
    except ValueError as e:
        raise CheckpointError(f"parameter device {device!r}: {e}") from None
    try:
        half = half_cls(cfg)
        load_half(half, state)
    except (ValueError, RuntimeError) as e:
        raise CheckpointError(f"{half_cls.__name__} from {name}: {e}") from None
    return cfg, half.to(dev).eval()


def export_checkpoint(src, dst, half: bool = True) -> Path:
    """A training checkpoint -> a shipped one: model and config only (optimizer dropped), fp16 storage by
    default; `extra` keeps where it came from (step, args) so the file documents itself."""
    cfg, state, extra = load_checkpoint(src)
    from torch import nn

    class _Holder(nn.Module):  # save_checkpoint takes a module; this one just holds the tensors
        def state_dict(self, *a, **k):
            return state

    keep = {"exported_from": str(src), "step": extra.get("step"), "args": extra.get("args", {})}
    return save_checkpoint(dst, _Holder(), cfg, keep, half=half)
