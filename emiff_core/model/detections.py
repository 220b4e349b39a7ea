"""Detections of one frame: the typed hand-off from the head to evaluation, the wire and the nodes."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emiff_core.geometry.boxes import BOX_DIM


@dataclass
class Detections:
    """boxes (N, 7) float64 in vehicle_lidar, layout (x, y, z, l, w, h, yaw) with centre z
    (emiff_core/geometry/boxes.py); scores (N,) float64 in [0, 1], sorted high to low by predict()."""
    boxes: np.ndarray
    scores: np.ndarray

    def __post_init__(self) -> None:
        self.boxes = np.asarray(self.boxes, dtype=np.float64).reshape(-1, BOX_DIM)
        self.scores = np.asarray(self.scores, dtype=np.float64).reshape(-1)
        if len(self.boxes) != len(self.scores):
            raise ValueError(f"Detections: {len(self.boxes)} boxes but {len(self.scores)} scores")

    def __len__(self) -> int:
        return len(self.scores)

    @classmethod
    def empty(cls) -> "Detections":
        return cls(np.zeros((0, BOX_DIM)), np.zeros(0))
