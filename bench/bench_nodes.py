"""Node overhead and end-to-end latency at a preset (default lite), two node processes on this machine.

    .venv/bin/python bench/bench_nodes.py [--preset lite] [--pairs 8] [--checkpoint CK] [--data ROOT]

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
The first frame of each phase is left out (one-off initialisation in phase 1).
Without --checkpoint a randomly initialised checkpoint of the preset is used (timing does not depend on
the weights; its classifier is spread out so that NMS sees boxes). Without --data, synthetic pairs at the
default 960x540 are generated into a temporary folder.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from msg_codec.diagnostics import diagnostic_values  # noqa: E402
from msg_codec.ros_env import ros_env  # noqa: E402
from tests.nodes.harness import DETECTIONS, DIAGNOSTICS, INFRA_INPUTS, VEHICLE_INPUTS, Bus, start_node, stop, wait_ready  # noqa: E402


def make_checkpoint(preset: str, path: Path) -> Path:
    import torch
    from emiff_core.checkpoint import save_checkpoint
    from emiff_core.model.config import resolve
    from emiff_core.model.detector import EmiffDetector
    torch.manual_seed(0)
    cfg = resolve(preset, score_thr=0.2)
    model = EmiffDetector(cfg)
    with torch.no_grad():
        torch.nn.init.normal_(model.vehicle.head.conv_cls.weight, std=30.0)
        model.vehicle.head.conv_cls.bias.fill_(-6.0)
    return save_checkpoint(path, model, cfg)


def pct(v) -> str:
    v = np.asarray(v, np.float64)
    return f"{np.percentile(v, 50):8.1f} {np.percentile(v, 95):8.1f}"


PHASES = ("each node on its own", "as a pipeline")


def run(a, work: Path) -> None:
    from replay.convert import convert
    from replay.synthetic.cli import generate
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
    nodes = {"infra": start_node("infra", env, logs["infra"], {"checkpoint": ck, "wire": a.wire}),
             "vehicle": start_node("vehicle", env, logs["vehicle"], {"checkpoint": ck, "wait_ms": 60000.0})}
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
        bus.wait_count(DIAGNOSTICS, n, 30, name="emiff_vehicle_node")
    finally:
        codes = {k: stop(p) for k, p in nodes.items()}
        bus.close()
    print(f"preset {a.preset}, wire {a.wire}, {a.pairs - 1} frames timed per phase, exit codes {codes}")
    report(bus, e2e, a.pairs)


def report(bus: Bus, e2e: list[float], m: int) -> None:
    got = bus.got[DIAGNOSTICS]
    v_all = [d for d in (diagnostic_values(r.msg, "emiff_vehicle_node") for r in got) if d]
    i_all = [d for d in (diagnostic_values(r.msg, "emiff_infra_node") for r in got) if d]
    f = lambda ds, k: [float(d[k]) for d in ds]  # noqa: E731

    def callback_ms(ds_all: list[dict], sl: slice) -> list[float]:
        """Per frame: its callback + the node's io callbacks since the previous frame (io_s is cumulative)."""
        io_s = f(ds_all, "io_s")
        return [float(ds_all[k]["frame_ms"]) + 1e3 * (io_s[k] - io_s[k - 1]) for k in range(sl.start, sl.stop)]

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
                               ("vehicle", v, ("decode_ms", "prepare_ms", "model_ms", "frame_ms", "waited_ms"))):
            for k in keys:
                print(f"  {side + '.' + k:<27}{pct(f(ds, k))}")
        print(f"feature: {v[-1]['feature_payload_bytes']} B payload, {v[-1]['feature_frame_bytes']} B frame; "
              f"fused {sum(d['fused'] == '1' for d in v)}/{len(v)}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="lite")
    p.add_argument("--pairs", type=int, default=8, help="pairs per phase")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--wire", default="fp32")
    p.add_argument("--domain", type=int, default=57, help="ROS_DOMAIN_ID for this run (1..101)")
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench_nodes_") as d:
        run(a, Path(d))
    return 0


if __name__ == "__main__":
    sys.exit(main())
