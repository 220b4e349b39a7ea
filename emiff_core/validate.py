"""Run a detector over a list of pairs and score it: `emiff eval --checkpoint` and validation in `emiff train`.

The pairs come from the reader (`load_pairs(..., async_k=K)`: VIC-Async-k pairs vehicle frame i with the
infrastructure frame i-k, calibration of the frame used), through the test pipeline, the model as trained
(InfraHalf -> simulated wire -> VehicleHalf, emiff_core.infer.predict_batch), then the DAIR-V2X evaluator.

Pose error (`pose_noise_m` = sigma): the relative pose the vehicle uses for the infrastructure camera is
off by a translation n = (n_x, n_y, 0), n ~ N(0, sigma^2) per axis, drawn per frame from (seed, frame index):
E_i' = E_i @ T(n), i.e. the vehicle believes each of its points is n further than it is when it looks it
up in the infra image. The official code's `t_noise_range` adds the same kind of translation noise to
world -> infra LiDAR; isotropic in x/y, so only the frame it is drawn in differs.
"""
from __future__ import annotations

import sys
import time
from dataclasses import replace

import numpy as np
import torch

from emiff_core.data.pipeline import PairDataset, make_collate
from emiff_core.geometry.boxes import corners_mmdet3d
from emiff_core.results import write_results
from emiff_core.scoring import score

CAR_LABEL = 2


class FrameProgress:
    """`label [#####.....] 12/180 0.41 s/frame eta 1.2 min` on stderr: in place on a terminal, else every N."""

    def __init__(self, total: int, label: str = "eval", every: int = 20, stream=None, enabled: bool = True):
        self.total, self.label, self.every, self.enabled = total, label, max(1, every), enabled
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.t0 = time.perf_counter()

    def update(self, done: int) -> None:
        if not self.enabled or (not self.tty and done % self.every and done != self.total):
            return
        rate = (time.perf_counter() - self.t0) / max(done, 1)
        frac = done / max(self.total, 1)
        bar = "#" * int(20 * frac) + "." * (20 - int(20 * frac))
        line = f"{self.label} [{bar}] {done}/{self.total} {rate:.2f} s/frame eta {rate * (self.total - done) / 60:.1f} min"
        self.stream.write(("\r" + line + ("\n" if done == self.total else "")) if self.tty else line + "\n")
        self.stream.flush()


def perturb_infra_pose(E_i: torch.Tensor, sigma_m: float, rng: np.random.Generator) -> torch.Tensor:
    """E_i (B, 4, 4) vehicle_lidar -> infra camera; returns E_i @ T(n), n = (N(0, s^2), N(0, s^2), 0) per frame."""
    B = E_i.shape[0]
    T = torch.eye(4, dtype=E_i.dtype, device=E_i.device).repeat(B, 1, 1)         # (B, 4, 4)
    n = torch.as_tensor(rng.normal(0.0, sigma_m, size=(B, 2)), dtype=E_i.dtype, device=E_i.device)
    T[:, 0, 3], T[:, 1, 3] = n[:, 0], n[:, 1]
    return E_i @ T


def predict_pairs(model, pairs, device, no_infra: bool = False, pose_noise_m: float = 0.0, seed: int = 0,
                  out_dir=None, progress: bool = True) -> dict:
    """-> {vehicle_id: (corners (N, 8, 3) mmdet3d, labels (N,), scores (N,), ab_bytes)}, the evaluator's input.
    out_dir: also write one result JSON per frame there (emiff_core/results.py)."""
    from emiff_core.infer import predict_batch
    if pose_noise_m < 0:
        raise ValueError(f"pose_noise_m {pose_noise_m}: expected a standard deviation >= 0 (metres)")
    ds = PairDataset(pairs, model.cfg, train=False)
    collate = make_collate(model.cfg.pad_divisor)
    bar = FrameProgress(len(ds), "eval", enabled=progress)
    was_training = model.training
    model.eval()
    results = {}
    try:
        for i in range(len(ds)):
            batch = collate([ds[i]]).to(device)
            if pose_noise_m > 0:
                rng = np.random.default_rng([seed, i])
                batch.inf = replace(batch.inf, E=perturb_infra_pose(batch.inf.E, pose_noise_m, rng))
            dets, ab = predict_batch(model, batch, no_infra)
            vid, d = batch.vehicle_ids[0], dets[0]
            if out_dir is not None:
                write_results(out_dir, vid, d.boxes, d.scores, ab[0])
            corners = corners_mmdet3d(d.boxes) if len(d) else np.zeros((0, 8, 3))
            results[vid] = (corners, np.full(len(d), CAR_LABEL), d.scores, float(ab[0]))
            bar.update(i + 1)
    finally:
        model.train(was_training)
    return results


def evaluate_model(model, pairs, device, protocol: str = "dair", **kw) -> dict:
    """predict_pairs + score -> the AP table (emiff_core/evaluate.py layout)."""
    return score(pairs, predict_pairs(model, pairs, device, **kw), protocol)[0]


def pairing_manifest(pairs) -> dict[str, dict]:
    """{vehicle_id: {infra_id, infra_image, time_diff_ms}}: which infrastructure frame each vehicle frame used."""
    return {p.vehicle_id: {"infra_id": p.infra_id, "infra_image": str(p.infra_image),
                           "time_diff_ms": float(p.time_diff_ms)} for p in pairs}
