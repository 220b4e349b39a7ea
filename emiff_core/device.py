"""Device choice and mixed precision, in one place for training, inference and the nodes.

The official config trains in fp32 (docs/model.md#input-and-schedule). Mixed precision is an option on CUDA:
bf16 where the GPU supports it (no loss scaling needed), else fp16 with a GradScaler.
"""
from __future__ import annotations

import contextlib

import torch

DEVICE_CHOICES = ("auto", "cpu", "cuda")


def pick_device(name: str = "auto", local_rank: int = 0) -> torch.device:
    """'auto' -> cuda:local_rank when a GPU is visible, else cpu. 'cuda' without a GPU is an error."""
    if name not in DEVICE_CHOICES and not name.startswith("cuda:"):
        raise ValueError(f"device {name!r}: expected one of {', '.join(DEVICE_CHOICES)} or cuda:N")
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ValueError(f"device {name!r}: no CUDA device visible (torch {torch.__version__}); use --device cpu")
    return torch.device(name if name.startswith("cuda:") else f"cuda:{local_rank}")


def autocast_dtype(device: torch.device) -> torch.dtype | None:
    """The mixed-precision dtype for `device`, or None where we run fp32 (CPU)."""
    if device.type != "cuda":
        return None
    return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16


def autocast(device: torch.device, enabled: bool):
    """torch.autocast on CUDA when enabled, else a no-op context."""
    dtype = autocast_dtype(device) if enabled else None
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type="cuda", dtype=dtype)


def full_precision(device: torch.device | str):
    """A region where autocast is off (CPU and CUDA alike): geometry (voxel projection, sampling coordinates,
    box decoding) runs in float32/float64 there even inside a mixed-precision forward. Under bf16 autocast the
    projection matmul would put sampled pixels 4.5-15 px off (fp16: inf), docs/realtime.md."""
    dev_type = torch.device(device).type
    return torch.autocast(device_type=dev_type if dev_type in ("cpu", "cuda") else "cpu", enabled=False)


def make_grad_scaler(device: torch.device, enabled: bool):
    """A GradScaler only for fp16 autocast (bf16 has fp32's range); otherwise None."""
    if enabled and autocast_dtype(device) is torch.float16:
        return torch.amp.GradScaler("cuda")
    return None


def resolve_amp(amp: bool | None, device: torch.device) -> bool:
    """--amp/--no-amp; default (None) is on for CUDA and off for CPU. --amp on CPU is refused."""
    if amp is None:
        return device.type == "cuda"
    if amp and device.type != "cuda":
        raise ValueError("--amp needs a CUDA device (CPU runs fp32, as the official config); drop --amp or use --device cuda")
    return amp


def cores_available() -> int:
    """CPU cores this process may run on (its affinity mask, e.g. a taskset or a container's cpuset)."""
    import os
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:       # not Linux
        return os.cpu_count() or 1


def torch_threads(requested: int = 0) -> int:
    """Intra-op threads for a node's model: `requested` when > 0, else every core the process may use.
    Why all of them even with two nodes on one host: docs/realtime.md (measured both ways)."""
    return requested if requested > 0 else cores_available()
