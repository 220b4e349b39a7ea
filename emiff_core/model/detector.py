"""Training composition: InfraHalf + the link + VehicleHalf in one module (docs/architecture.md#conventions).

The state dict keys are `infra.*` and `vehicle.*`, so each node loads its half from one training
checkpoint (`split_state_dict`). `wire` simulates what crossing the link does to f_T (codec's
wire_sim: fp16 rounding or int8 quantisation, straight-through in the backward pass), so a model can be
trained for the dtype it will be deployed with; None or "fp32" (msg_codec.quantize.WireSetting) is the
paper's setting (docs/model.md#fc-feature-compressor).
"""
from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor, nn

from msg_codec.quantize import WireSetting  # the wire setting's one type (numpy only, no ROS)

from .config import ModelConfig
from .infra_half import InfraHalf
from .vehicle_half import VehicleHalf
from .views import ViewBatch
from .wire_sim import simulate_wire


@dataclass
class PairBatch:
    """The model's input. emiff_core.data.pipeline.Batch has the same attribute names and works as it is."""
    veh_img: Tensor | None            # (B, 3, H_pad, W_pad), normalised, padded (docs/model.md#input-and-schedule)
    inf_img: Tensor | None            # (B, 3, H_pad_i, W_pad_i)
    veh: ViewBatch | None
    inf: ViewBatch | None
    infra_valid: Tensor | None = None  # (B,) bool: False = this frame's infra view is missing


class EmiffDetector(nn.Module):
    """forward(batch) -> HeadOutput. `batch` is emiff_core.data.pipeline.Batch (or anything with
    veh_img (B, 3, H, W), inf_img (B, 3, H_i, W_i), veh / inf (ViewBatch), optional infra_valid (B,) bool)."""

    def __init__(self, cfg: ModelConfig, wire: "str | WireSetting | None" = None):
        super().__init__()
        self.cfg = cfg
        self.wire = WireSetting.parse(wire)
        self.infra = InfraHalf(cfg) if cfg.use_infra else None
        self.vehicle = VehicleHalf(cfg)

    def transmit(self, img_i: Tensor) -> Tensor:
        """The infrastructure half and the simulated link: f_T as the vehicle node would decode it."""
        f_T = self.infra(img_i)                     # (B, c, h, w)
        if self.wire.lossy:
            f_T = simulate_wire(f_T, self.wire.dtype, self.wire.quant)
        return f_T

    def forward(self, batch):
        cfg = self.cfg
        img_i = getattr(batch, "inf_img", None)
        f_T = self.transmit(img_i) if (self.infra is not None and img_i is not None) else None
        img_v = batch.veh_img if cfg.use_vehicle else None
        return self.vehicle(img_v, batch.veh if cfg.use_vehicle else None, f_T,
                            batch.inf if f_T is not None else None, getattr(batch, "infra_valid", None))

    def loss(self, out, gt_boxes: list[Tensor]) -> dict[str, Tensor]:
        return self.vehicle.head.loss(out, gt_boxes)

    def predict(self, out):
        return self.vehicle.head.predict(out)


def split_state_dict(sd: dict[str, Tensor]) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """An EmiffDetector state dict -> (InfraHalf state dict, VehicleHalf state dict), prefixes removed."""
    bad = [k for k in sd if not k.startswith(("infra.", "vehicle."))]
    if bad:
        raise ValueError(f"not an EmiffDetector state dict: keys {bad[:3]} start with neither 'infra.' nor 'vehicle.'")
    infra = {k[len("infra."):]: v for k, v in sd.items() if k.startswith("infra.")}
    vehicle = {k[len("vehicle."):]: v for k, v in sd.items() if k.startswith("vehicle.")}
    return infra, vehicle


def load_half(half: nn.Module, sd: dict[str, Tensor]) -> None:
    """Load the matching half of a detector state dict into an InfraHalf or a VehicleHalf (strict)."""
    infra, vehicle = split_state_dict(sd)
    part = infra if isinstance(half, InfraHalf) else vehicle
    if not part:
        raise ValueError(f"the checkpoint has no {'infra' if isinstance(half, InfraHalf) else 'vehicle'} half")
    half.load_state_dict(part, strict=True)
