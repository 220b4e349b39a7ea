"""Node overhead and end-to-end latency at a preset (default lite), two node processes on this machine.

    .venv/bin/python bench/bench_nodes.py [--preset lite] [--pairs 8] [--checkpoint CK] [--data ROOT] [--no-fast] [--ahead] [--bf16] [--json]

Frames go one at a time (the next pair is published when the previous detections arrived), so each number
is one frame's own cost, not queueing. Two phases of --pairs pairs each, the same two node processes:
  1. each node on its own: the infrastructure pair is published, its feature awaited, then the vehicle pair,
     so the two nodes never compute at once (as on their two machines: roadside unit, car);
  2. as a pipeline: both sides of a pair published together; the vehicle node decodes its image while the
     infrastructure node computes, then waits for the feature (both share this machine's cores).
Reported:
  - per node and phase, the share of callback time spent outside the model call (target < 5 %):
    (callback time - model time) / callback time summed over the frames, and the median of the per-frame
    shares (robust to a frame the scheduler delayed); callback time = the frame's callback plus the node's
    other callbacks and its diagnostics message (infrastructure: camera_info and pose; vehicle:
    subscriptions, pairing timer); the JPEG decode of the camera image (cv2.imdecode, a fixed cost per
    image size) is also given as a share of the callback time;
  - end-to-end latency: vehicle image published -> detections received in this process, p50 / p95; in phase 2
    it includes the infrastructure node's work, since the vehicle waits for the frame's own feature;
  - the nodes' stage latencies from /diagnostics.
  - node over plain: in phase 1, after each node frame (nodes idle), this process runs the same frame through
    the plain functions (run_infra, then run_vehicle with the feature the infrastructure node sent), on
    models loaded and warmed up on this thread as the nodes do; per frame the node's run time (decode +
    prepare + model [+ encode]; vehicle: + the stages it computed ahead, vehicle_feature_ms and
    infra_scales_ms) over the plain one, median over the frames: node and plain interleaved;
  - vehicle_frame_ms_p50 is the frame's own run once its feature is decided (what the latency sees);
    vehicle_compute_ms_p50 adds the stages computed ahead (what the cores spend per frame: <= 100 ms for 10 Hz);
  - exact_max_diff: the same frames through the eager and the fast model in this process, the largest
    difference of boxes and scores (inf if the box counts differ) and of the infrastructure f_T.
--json ends the output with one JSON line of the headline numbers (frame p50s, end to end, ratios, diffs).
The first frame of each phase is left out (one-off initialisation in phase 1).
Without --checkpoint a randomly initialised checkpoint of the preset is used (timing does not depend on
the weights; its classifier is spread out so that NMS sees boxes). Without --data, synthetic pairs at the
default 960x540 are generated into a temporary folder.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from msg_codec.diagnostics import INFRA_NODE, VEHICLE_NODE, read_frame_diagnostics  # noqa: E402
from ros_runtime.ros_env import ros_env  # noqa: E402
from msg_codec.topics import (INFRA_CAM_POSE, INFRA_IMAGE, INFRA_INFO, VEHICLE_CAM_POSE, VEHICLE_IMAGE,  # noqa: E402
                              VEHICLE_INFO, VEHICLE_POSE)
from tests.nodes.harness import DETECTIONS, DIAGNOSTICS, INFRA_INPUTS, VEHICLE_INPUTS, Bus, start_node, stop, wait_ready  # noqa: E402


def make_checkpoint(preset: str, path: Path) -> Path:
    import torch
    from emiff_core.checkpoint import save_checkpoint
    from emiff_core.model.config import resolve
    from emiff_core.model.detector import EmiffDetector
    torch.manual_seed(0)
    cfg = resolve(preset, score_thr=0.2)
    model = EmiffDetector(cfg)
    w = model.vehicle.head.conv_cls.weight                 # (2, C3, 1, 1)
    with torch.no_grad():   # spread scores, as wide at every preset: std 30 at lite's 32 inputs, less at paper's 256
        torch.nn.init.normal_(w, std=30.0 * (32 / w[0].numel()) ** 0.5)
        model.vehicle.head.conv_cls.bias.fill_(-6.0)
    return save_checkpoint(path, model, cfg)


def pct(v) -> str:
    v = np.asarray(v, np.float64)
    return f"{np.percentile(v, 50):8.1f} {np.percentile(v, 95):8.1f}"


PHASES = ("each node on its own", "as a pipeline")
# a vehicle frame's compute: its own run and the stages done ahead while it waited (node parameter ahead)
VEHICLE_COMPUTE = ("decode_ms", "prepare_ms", "model_ms", "vehicle_feature_ms", "infra_scales_ms")


def pair_inputs(bus: Bus, k: int):
    """Pair k's replay messages as the plain functions' inputs: (InfraInput, VehicleInput)."""
    from rclpy.serialization import deserialize_message
    from emiff_infra_node.core import InfraInput
    from emiff_vehicle_node.core import VehicleInput
    from msg_codec.camera import camera_info_arrays, camera_info_r, join_camera, pose_to_T
    from replay.mcap_io import msg_class
    m = {r.topic: deserialize_message(r.data, msg_class(r.type_name)) for r in bus.pairs[k]
         if r.topic in (VEHICLE_IMAGE, VEHICLE_INFO, VEHICLE_CAM_POSE, VEHICLE_POSE, INFRA_IMAGE, INFRA_INFO,
                        INFRA_CAM_POSE)}   # not /tf (tf2_msgs is not on PyPI)
    cam = {side: (m[info], pose_to_T(m[pose])) for side, info, pose in (("vehicle", VEHICLE_INFO, VEHICLE_CAM_POSE),
                                                                          ("infrastructure", INFRA_INFO, INFRA_CAM_POSE))}
    T_cam = {side: join_camera(T, camera_info_r(info)) for side, (info, T) in cam.items()}   # as the nodes do
    K_i, _, w, h = camera_info_arrays(cam["infrastructure"][0])
    inf = InfraInput(bytes(m[INFRA_IMAGE].data), K_i, (w, h), T_cam["infrastructure"],
                     bus.infra_stamp(k))
    K_v = camera_info_arrays(cam["vehicle"][0])[0]
    stamp = next(r.log_time_ns for r in bus.pairs[k] if r.topic == VEHICLE_IMAGE)
    veh = VehicleInput(bytes(m[VEHICLE_IMAGE].data), K_v, T_cam["vehicle"],
                       pose_to_T(m[VEHICLE_POSE]), stamp)
    return inf, veh


def canonical(dets):
    """Boxes and scores sorted by score, then x, then y: boxes of equal score (a random head saturates at 1.0)
    leave NMS in either order, which is no difference of the numbers."""
    order = np.lexsort((np.round(dets.boxes[:, 1], 4), np.round(dets.boxes[:, 0], 4), -np.round(dets.scores, 6)))
    return type(dets)(dets.boxes[order], dets.scores[order])


class Plain:
    """Both halves loaded and warmed up on this thread (fast as the nodes, and eager for exact_max_diff)."""

    def __init__(self, ck, fast: bool, wire: str, threads: int, bf16: bool = False):
        import torch
        from emiff_core.device import torch_threads
        from emiff_infra_node import core as ic
        from emiff_vehicle_node import core as vc
        torch.set_num_threads(torch_threads(threads))     # as many as each node
        self.ic, self.vc, self.wire = ic, vc, ic.parse_wire(wire, False)
        self.cfg, self.infra = ic.load_model(str(ck), "", "cpu", fast=fast, warm=True, bf16=bf16)
        _, self.vehicle = vc.load_model(str(ck), "", "cpu", fast=fast, warm=True, bf16=bf16)
        _, self.infra_eager = ic.load_model(str(ck), "", "cpu", warm=True)
        _, self.vehicle_eager = vc.load_model(str(ck), "", "cpu", warm=True)
        self.ms = {"infra": [], "vehicle": []}
        self.diff = 0.0

    def frame(self, inp_i, inp_v, feature_bytes: bytes) -> None:
        """The timed plain run of one frame (the node's feature), then the eager-vs-fast comparison."""
        out_i = self.ic.run_infra(self.cfg, self.infra, inp_i, 0, self.wire)
        self.ms["infra"].append(sum(out_i.timings_ms.values()))
        feature = self.vc.decode_feature(feature_bytes, self.cfg)
        out_v = self.vc.run_vehicle(self.cfg, self.vehicle, inp_v, feature)
        self.ms["vehicle"].append(sum(out_v.timings_ms.values()))
        ref_i = self.ic.run_infra(self.cfg, self.infra_eager, inp_i, 0, self.wire)
        f_fast = self.vc.decode_feature(out_i.frame, self.cfg).f_T
        f_ref = self.vc.decode_feature(ref_i.frame, self.cfg).f_T
        ref_v = canonical(self.vc.run_vehicle(self.cfg, self.vehicle_eager, inp_v, feature).detections)
        got = canonical(out_v.detections)
        d = float(np.abs(f_fast - f_ref).max())
        if len(got) != len(ref_v):
            d = float("inf")
        elif len(got):
            d = max(d, float(np.abs(got.boxes - ref_v.boxes).max()), float(np.abs(got.scores - ref_v.scores).max()))
        self.diff = max(self.diff, d)


def run(a, work: Path) -> dict:
    from msg_codec.feature_frame import msg_to_frame_bytes
    from replay.convert import convert
    from replay.synthetic.dataset import generate
    from tests.nodes.harness import FEATURE
    root, n = a.data, 2 * a.pairs
    if root is None:
        root = work / "dair"
        generate(root, n, seed=3, frames_per_scene=n, workers=2, progress=None)
    convert(root, work / "pairs.mcap", split="all", limit=n, progress=False)
    ck = a.checkpoint or make_checkpoint(a.preset, work / f"{a.preset}.pt")
    env = ros_env(domain_id=a.domain, log_dir=work)
    bus = Bus(env, work / "pairs.mcap")
    if len(bus.pairs) < n:
        raise SystemExit(f"{root}: {len(bus.pairs)} pairs, the two phases need {n} (2 x --pairs)")
    logs = {k: work / f"{k}.log" for k in ("infra", "vehicle")}
    common = {"checkpoint": ck, "fast": str(a.fast).lower(), "threads": a.node_threads, "bf16": str(a.bf16).lower()}
    nodes = {"infra": start_node("infra", env, logs["infra"], {**common, "wire": a.wire}),
             "vehicle": start_node("vehicle", env, logs["vehicle"], {**common, "wait_ms": 60000.0,
                                                                      "ahead": str(a.ahead).lower()})}
    plain = Plain(ck, a.fast, a.wire, a.node_threads, a.bf16)
    e2e = []
    try:
        for k, p in nodes.items():
            wait_ready(p, logs[k], 600)
        bus.wait_matched(VEHICLE_INPUTS + INFRA_INPUTS)
        for k in range(n):
            bus.publish_pair(k, sides=("infrastructure",))
            if k < a.pairs:   # phase 1: the feature is out before the vehicle frame comes
                bus.wait_count(DIAGNOSTICS, k + 1, timeout_s=600, name="emiff_infra_node")
            t0 = time.time_ns()
            bus.publish_pair(k, sides=("vehicle",))
            r = bus.wait_count(DETECTIONS, k + 1, timeout_s=600)[-1]
            e2e.append((r.recv_ns - t0) / 1e6)
            if k < a.pairs:   # the nodes are idle now: the same frame through the plain functions
                bus.wait_count(DIAGNOSTICS, k + 1, timeout_s=60, name="emiff_vehicle_node")
                plain.frame(*pair_inputs(bus, k), msg_to_frame_bytes(bus.got[FEATURE][k].msg))
        bus.wait_count(DIAGNOSTICS, n, 30, name="emiff_vehicle_node")
    finally:
        codes = {k: stop(p) for k, p in nodes.items()}
        bus.close()
    print(f"preset {a.preset}, wire {a.wire}, fast {a.fast}, {a.pairs - 1} frames timed per phase, exit codes {codes}")
    return report(bus, e2e, a.pairs, plain)


def report(bus: Bus, e2e: list[float], m: int, plain: Plain) -> dict:
    got = bus.got[DIAGNOSTICS]
    v_all = [d for d in (read_frame_diagnostics(r.msg, VEHICLE_NODE) for r in got) if d is not None]
    i_all = [d for d in (read_frame_diagnostics(r.msg, INFRA_NODE) for r in got) if d is not None]
    f = lambda ds, k: [d.number(k) for d in ds]  # noqa: E731

    def callback_ms(ds_all: list, sl: slice) -> list[float]:
        """Per frame: its callback + the node's io callbacks since the previous frame (io_s is cumulative)."""
        io_s = f(ds_all, "io_s")
        return [ds_all[k].timings_ms["frame_ms"] + 1e3 * (io_s[k] - io_s[k - 1]) for k in range(sl.start, sl.stop)]

    for ph, name in enumerate(PHASES):
        sl = slice(ph * m + 1, (ph + 1) * m)       # the phase's frames less its first
        v, i, lat = v_all[sl], i_all[sl], e2e[sl]
        print(f"\nphase {ph + 1}: {name}")
        print("| node | callback ms/frame | model ms/frame | outside the model | median frame | of it JPEG decode |")
        print("|---|---|---|---|---|---|")
        for node, cb, model, dec in (("infrastructure", callback_ms(i_all, sl), f(i, "model_ms"), f(i, "decode_ms")),
                                     ("vehicle", callback_ms(v_all, sl), f(v, "model_ms"), f(v, "decode_ms"))):
            share = 100 * (sum(cb) - sum(model)) / sum(cb)
            median = 100 * float(np.median([(c - m_) / c for c, m_ in zip(cb, model)]))
            print(f"| {node} | {np.mean(cb):.1f} | {np.mean(model):.1f} | {share:.2f} % | {median:.2f} % | "
                  f"{100 * sum(dec) / sum(cb):.2f} % |")
        print("latency ms                       p50      p95")
        print(f"end to end (publish -> dets) {pct(lat)}")
        for side, ds, keys in (("infra", i, ("decode_ms", "prepare_ms", "model_ms", "encode_ms", "frame_ms")),
                               ("vehicle", v, ("decode_ms", "prepare_ms", "model_ms", "vehicle_feature_ms",
                                               "infra_scales_ms", "frame_ms", "waited_ms"))):
            for k in keys:
                print(f"  {side + '.' + k:<27}{pct(f(ds, k))}")
        print(f"feature: {v[-1].feature_payload_bytes} B payload, {v[-1].feature_frame_bytes} B frame; "
              f"fused {sum(d.fused for d in v)}/{len(v)}")
    print("\nframe ms in order (both phases): vehicle " + " ".join(f"{d.number('frame_ms'):.0f}" for d in v_all)
          + "; plain " + " ".join(f"{x:.0f}" for x in plain.ms["vehicle"]))
    sl = slice(1, m)                                # phase 1 less its first frame
    run_ms = {"infra": [sum(d.number(k) for k in ("decode_ms", "prepare_ms", "model_ms", "encode_ms")) for d in i_all[sl]],
              "vehicle": [sum(d.number(k) for k in VEHICLE_COMPUTE) for d in v_all[sl]]}
    ratio = {k: float(np.median(np.divide(run_ms[k], plain.ms[k][sl]))) for k in run_ms}
    print("\nnode over plain (phase 1, same frames, interleaved)   node ms p50  plain ms p50  median ratio")
    for k in run_ms:
        print(f"  {k:<50}{np.median(run_ms[k]):8.1f} {np.median(plain.ms[k][sl]):12.1f} {ratio[k]:10.3f}")
    print(f"exact_max_diff (fast vs eager: boxes, scores, f_T) {plain.diff:.3g}")
    return {"vehicle_frame_ms_p50": float(np.median(f(v_all[sl], "frame_ms"))),
            "vehicle_compute_ms_p50": float(np.median(run_ms["vehicle"])),
            "infra_frame_ms_p50": float(np.median(f(i_all[sl], "frame_ms"))),
            "end_to_end_ms_p50": float(np.median(e2e[m + 1:2 * m])),
            "end_to_end_own_ms_p50": float(np.median(e2e[1:m])),
            "vehicle_node_over_plain": ratio["vehicle"], "infra_node_over_plain": ratio["infra"],
            "vehicle_plain_ms_p50": float(np.median(plain.ms["vehicle"][sl])),
            "infra_plain_ms_p50": float(np.median(plain.ms["infra"][sl])),
            "exact_max_diff": plain.diff}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="lite")
    p.add_argument("--pairs", type=int, default=8, help="pairs per phase")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--wire", default="fp32")
    p.add_argument("--domain", type=int, default=57, help="ROS_DOMAIN_ID for this run (1..101)")
    p.add_argument("--fast", action=argparse.BooleanOptionalAction, default=True, help="the nodes' exact fast path")
    p.add_argument("--ahead", action=argparse.BooleanOptionalAction, default=False,
                   help="the vehicle node's stages computed ahead while a frame waits (its ahead parameter)")
    p.add_argument("--bf16", action="store_true", help="the nodes' (and plain models') bf16 option: NOT exact, "
                   "so exact_max_diff is then bf16 vs eager")
    p.add_argument("--json", action="store_true", help="end with one JSON line of the headline numbers")
    p.add_argument("--node-threads", type=int, default=0, help="the nodes' threads parameter (0: every core)")
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench_nodes_") as d:
        out = run(a, Path(d))
    import torch
    out.update(preset=a.preset, fast=a.fast, ahead=a.ahead, bf16=a.bf16, threads=torch.get_num_threads(), pairs=a.pairs,
               load_avg_1min=__import__("os").getloadavg()[0])
    if a.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
