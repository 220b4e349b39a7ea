"""`emiff link`: the infrastructure node and the vehicle node on two hosts joined by a rate-limited link.

    emiff link [--rate 6mbit] [--frames N] [--wire W] [--checkpoint CK] [--json]       (as root)

Two network namespaces (emiff_cli/link_net.py) joined by a veth pair with a tbf rate limit each way:
  infrastructure host: infra node, a replay of the infrastructure camera topics, a recorder of the feature
                       and the infra node's diagnostics (both local: they never cross the link);
  vehicle host:        vehicle node, a replay of the vehicle camera and pose topics, a recorder of the
                       detections and the vehicle node's diagnostics, and the packet capture (link_wire.py).
Two replays, one per side, start at the same wall-clock instant with wall-clock stamps (`--start-at`,
`--shift-stamps`), at the recording's real rate (10 Hz), not lock-step. Every process uses the Fast DDS
UDP-only profile ros_runtime/fastdds_udp.xml (no shared memory, so nothing bypasses the link; discovery by
multicast on the veth). The only user data that crosses is /infrastructure/emiff/feature (the infra node's
diagnostics go to /infrastructure/diagnostics on its own host); the vehicle needs nothing else from the
infrastructure (its camera K and pose travel inside the feature frame). GT for scoring comes from the
dataset. Teardown (processes, namespaces, veth) runs on exit, Ctrl-C and failure; what is left is reported
(`left_behind`). More in docs/link.md.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from emiff_cli import link_net
from emiff_cli.demo import DemoError, check_checkpoint, ensure_data
from emiff_cli.launch import Launcher, Proc
from msg_codec.topics import (DETECTIONS, DIAGNOSTICS as VEHICLE_DIAG, FEATURE, INFRA_CAM_POSE,
                              INFRA_DIAGNOSTICS as INFRA_DIAG, INFRA_IMAGE, INFRA_INFO, VEHICLE_CAM_POSE, VEHICLE_IMAGE,
                              VEHICLE_INFO, VEHICLE_POSE)

UDP_PROFILE = Path(__file__).resolve().parent.parent / "ros_runtime" / "fastdds_udp.xml"
WIRES = ("fp32", "fp16", "int8-per-tensor", "int8-per-channel")
FRAME_PERIOD_NS = 100_000_000   # DAIR-V2X-C: 10 Hz
WINDOW_DRAIN_S = 1.0     # bytes per frame are counted from the first frame to the last frame + this
REPLAY_LEAD_S = 12.0     # replays start this long before the common first-message instant (discovery, loading)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="emiff link", description=__doc__.split("\n")[0])
    p.add_argument("--rate", default="6mbit", help="link rate each way, tc units (1mbit, 27mbit) or 'none' (default 6mbit)")
    p.add_argument("--queue-ms", type=float, default=100.0, help="tbf queue limit in ms of the rate (default 100)")
    p.add_argument("--frames", type=int, default=20, help="vehicle frames to replay (default 20)")
    p.add_argument("--wire", default="fp32", help=f"{', '.join(WIRES)}, each optionally +zstd (default fp32)")
    p.add_argument("--checkpoint", default="", help="default: the shipped lite checkpoint")
    p.add_argument("--preset", default="", help="must match the checkpoint's (default: the checkpoint's)")
    p.add_argument("--data", type=Path, default=None, help="DAIR-V2X-C root (default: the demo's synthetic pairs)")
    p.add_argument("--split", default="val")
    p.add_argument("--device", default="cpu")
    p.add_argument("--infra", choices=("node", "precomputed"), default="node",
                   help="node: the infrastructure node computes each feature live (default); precomputed: its code "
                        "runs over the frames first and the features are sent at the real rate (link_features.py)")
    p.add_argument("--infra-ms", type=float, default=50.0,
                   help="precomputed: each feature leaves this long after its image stamp (default 50)")
    p.add_argument("--feature-depth", type=int, default=0,
                   help="precomputed: the feature writer's history depth (default 0: the node's, ros_runtime/qos.py)")
    p.add_argument("--feature-lifespan-ms", type=float, default=0.0,
                   help="precomputed: the feature writer's lifespan QoS (default 0: none, as the node)")
    p.add_argument("--max-age-ms", type=float, default=None, help="vehicle node max_age_ms (default: the node's)")
    p.add_argument("--wait-ms", type=float, default=None, help="vehicle node wait_ms (default: the node's)")
    p.add_argument("--domain", type=int, default=int(os.environ.get("ROS_DOMAIN_ID", "1") or 1),
                   help="ROS_DOMAIN_ID on both hosts (default: $ROS_DOMAIN_ID or 1)")
    p.add_argument("--out", type=Path, default=Path("emiff_link"), help="output folder (default ./emiff_link)")
    p.add_argument("--timeout", type=float, default=0.0, help="seconds before giving up (default 120 + 3 per frame)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object on the last line")
    return p


def parse_wire(text: str) -> tuple[str, bool]:
    """'int8-per-channel+zstd' -> ('int8-per-channel', True)."""
    wire, plus, extra = text.partition("+")
    if wire not in WIRES or (plus and extra != "zstd"):
        raise ValueError(f"--wire {text!r}: expected one of {', '.join(WIRES)}, optionally followed by +zstd")
    return wire, bool(plus)


def child_env(a, logs: Path) -> dict[str, str]:
    """ROS settings of every process on both hosts: the UDP profile, discovery on the subnet (the link)."""
    from ros_runtime.ros_env import ros_env
    base = dict(os.environ, FASTRTPS_DEFAULT_PROFILES_FILE=str(UDP_PROFILE), ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET")
    base.pop("ROS_STATIC_PEERS", None)
    return ros_env(a.domain, logs / "ros", base=base)


def host_procs(a, hosts: link_net.LinkHosts, out: Path, env: dict) -> tuple[list[Proc], list[Proc]]:
    """(capture and nodes, whose readiness is awaited; recorders)."""
    ns, py, logs = link_net.ns_cmd, sys.executable, out / "logs"
    wire, zstd = parse_wire(a.wire)
    # sensor_qos reliable: the cameras are replayed on the node's own host (no link), and a local replay must
    # lose no frame to a full UDP buffer on this loaded CPU (the nodes' default best_effort is for drivers)
    node = ["-p", f"device:={a.device}", "-p", "sensor_qos:=reliable"] + [
        x for k in ("checkpoint", "preset") if getattr(a, k) for x in ("-p", f"{k}:={getattr(a, k)}")]
    pairing = [x for k in ("max_age_ms", "wait_ms") if getattr(a, k) is not None
               for x in ("-p", f"{k}:={float(getattr(a, k))}")]
    first = [Proc("capture", ns(hosts.vehicle_ns, [py, "-m", "emiff_cli.link_wire", link_net.DEV, str(out / "wire.json"),
                                                   "--domain", str(a.domain)]), env, logs / "capture.log")]
    if a.infra == "node":
        first.append(Proc("infra", ns(hosts.infra_ns, [py, "-m", "emiff_infra_node", "--ros-args", *node, "-p",
                                                       f"wire:={wire}", "-p", f"zstd:={str(zstd).lower()}",
                                                       "-r", f"{VEHICLE_DIAG}:={INFRA_DIAG}"]), env, logs / "infra.log"))
    first.append(Proc("vehicle", ns(hosts.vehicle_ns, [py, "-m", "emiff_vehicle_node", "--ros-args", *node, *pairing]),
                      env, logs / "vehicle.log"))
    # each recorder also reads one small local input, so that its replay waits for it (--readers TOPIC=2)
    infra_topics = [FEATURE, INFRA_DIAG, INFRA_CAM_POSE] if a.infra == "node" else [FEATURE]
    recorders = [
        Proc("record_infra", ns(hosts.infra_ns, [py, "-m", "emiff_cli", "record", *infra_topics,
                                                 "-o", str(out / "infra.mcap"), "--discover-timeout", "300"]),
             env, logs / "record_infra.log"),
        Proc("record_vehicle", ns(hosts.vehicle_ns, [py, "-m", "emiff_cli", "record", DETECTIONS, VEHICLE_DIAG,
                                                     VEHICLE_POSE, "-o", str(out / "vehicle.mcap"), "--discover-timeout",
                                                     "300", "--count", str(a.frames), "--count-topic", VEHICLE_DIAG]),
             env, logs / "record_vehicle.log"),
    ]
    return first, recorders


def replay_procs(a, hosts, out: Path, env: dict, start_at_ns: int, n_frames: int) -> list[Proc]:
    """The two replays (one per host), both starting at `start_at_ns`; precomputed: the infrastructure host
    publishes the features (link_features.py) instead of its camera topics."""
    ns, py, logs = link_net.ns_cmd, sys.executable, out / "logs"
    common = ["--start-at", str(start_at_ns), "--shift-stamps", "--limit", str(n_frames), "--wait-subscribers", "300"]
    vehicle = [VEHICLE_IMAGE, VEHICLE_INFO, VEHICLE_CAM_POSE, VEHICLE_POSE]
    procs = [Proc("replay_vehicle", ns(hosts.vehicle_ns, [py, "-m", "emiff_cli", "replay", str(out / "input.mcap"),
                                                         *common, "--topics", *vehicle, "--readers", f"{VEHICLE_POSE}=2"]),
                  env, logs / "replay_vehicle.log")]
    if a.infra == "node":
        infra = [py, "-m", "emiff_cli", "replay", str(out / "input.mcap"), *common,
                 "--topics", INFRA_IMAGE, INFRA_INFO, INFRA_CAM_POSE, "--readers", f"{INFRA_CAM_POSE}=2"]
    else:   # the vehicle node (across the link) and the local recorder read the features
        infra = [py, "-m", "emiff_cli.link_features", str(out / "features.mcap"), "--start-at", str(start_at_ns),
                 "--readers", "2", "--depth", str(a.feature_depth), "--lifespan-ms", str(a.feature_lifespan_ms)]
    return [Proc("replay_infra", ns(hosts.infra_ns, infra), env, logs / "replay_infra.log"), *procs]


def wait_for_line(path: Path, text: str, timeout_s: float, stop, alive) -> bool:
    """True once `text` is in the log `path` (a child's readiness line); False on timeout, stop or its exit."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not stop.is_set():
        if path.is_file() and text in path.read_text(errors="replace"):
            return True
        if not alive():
            return False
        time.sleep(0.1)
    return False


class Run:
    """One link run: set up, play, measure, tear down (always)."""

    def __init__(self, a, out: Path, n_frames: int, span_ns: int):
        self.a, self.out, self.n_frames, self.span_ns = a, out, n_frames, span_ns
        self.hosts = link_net.LinkHosts.unique()
        self.launcher: Launcher | None = None
        self.marks: dict[str, dict] = {}          # counters at the replay start and at the end, per host
        self.start_at_ns = 0

    def log(self, line: str) -> None:
        print(f"emiff link: {line}", file=sys.stderr, flush=True)

    def pids(self) -> list[int]:
        procs = self.launcher.procs if self.launcher else []
        return [p.popen.pid for p in procs if p.popen is not None]

    def mark(self, name: str) -> None:
        self.marks[name] = {"infra": link_net.counters(self.hosts.infra_ns),
                            "vehicle": link_net.counters(self.hosts.vehicle_ns), "t_ns": time.time_ns()}

    def play(self, env: dict) -> dict[str, int | None]:
        a, out = self.a, self.out
        first, recorders = host_procs(a, self.hosts, out, env)
        self.launcher = L = Launcher(first + recorders, on_event=self.log)
        old = {s: signal.signal(s, lambda *_: L.stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            L.start(first[0])
            if not wait_for_line(first[0].log, "capturing on", 60, L.stop, lambda: first[0].popen.poll() is None):
                self.interrupted(L)
                raise DemoError(f"the packet capture did not start; see {first[0].log}")
            self.mark("setup")
            for proc in first[1:] + recorders:
                L.start(proc)
            for proc in first[1:]:
                if not wait_for_line(proc.log, "]: ready:", 600, L.stop, lambda p=proc: p.popen.poll() is None):
                    self.interrupted(L)
                    raise DemoError(f"{proc.name} node did not get ready; see {proc.log}")
            self.start_at_ns = time.time_ns() + int(REPLAY_LEAD_S * 1e9)
            replays = replay_procs(a, self.hosts, out, env, self.start_at_ns, self.n_frames)
            L.procs += replays
            for proc in replays:
                L.start(proc)
            while time.time_ns() < self.start_at_ns and not L.stop.is_set():
                time.sleep(0.01)
            self.mark("start")
            self.wait_for_end(L, recorders[1])
            self.mark("end")
            self.marks.setdefault("window", self.marks["end"])
        finally:
            for s, h in old.items():
                signal.signal(s, h)
        return L.shutdown()

    @staticmethod
    def interrupted(L: Launcher) -> None:
        if L.stop.is_set():        # Ctrl-C / SIGTERM, not a failure
            raise KeyboardInterrupt

    def wait_for_end(self, L: Launcher, rec_v: Proc) -> None:
        """Until the vehicle recorder has every frame's diagnostics (or the time limit); marks the window's end.
        KeyboardInterrupt on Ctrl-C/SIGTERM, DemoError when a process fails."""
        limit_s = self.a.timeout or 120 + 3 * self.n_frames
        deadline = time.monotonic() + limit_s
        window_end = self.start_at_ns + self.span_ns + int(WINDOW_DRAIN_S * 1e9)
        while not L.stop.is_set() and time.monotonic() < deadline:
            if "window" not in self.marks and time.time_ns() >= window_end:
                self.mark("window")
            failed = [p.name for p in L.procs if p.popen.poll() not in (None, 0)]
            if failed:
                raise DemoError(f"{', '.join(failed)} failed; see the logs in {self.out / 'logs'}")
            if rec_v.popen.poll() == 0:
                break
            time.sleep(0.1)
        self.interrupted(L)
        if rec_v.popen.poll() is None:
            self.log(f"timed out after {limit_s:.0f} s before {self.n_frames} detections; stopping")

    def execute(self, env: dict) -> tuple[dict, dict]:
        """(exit codes, left_behind); teardown in every case."""
        codes: dict = {}
        try:
            link_net.create(self.hosts, link_net.LinkShape(link_net.parse_rate(self.a.rate), self.a.queue_ms))
            self.log(f"hosts {self.hosts.infra_ns} ({link_net.INFRA_IP}) <-> {self.hosts.vehicle_ns} "
                     f"({link_net.VEHICLE_IP}), rate {self.a.rate}")
            codes = self.play(env)
        finally:
            if self.launcher is not None:
                codes = codes or self.launcher.shutdown()
            left = link_net.teardown(self.hosts, self.pids())
            if any(left.values()):
                self.log(f"left behind after teardown: {left}")
        return codes, left


def run(a) -> dict:
    from emiff_cli import link_summary as ls
    from emiff_core.data import load_pairs
    from replay.convert import convert
    link_net.check_permitted()
    parse_wire(a.wire)
    link_net.parse_rate(a.rate)
    out = a.out.resolve()
    (out / "logs").mkdir(parents=True, exist_ok=True)
    for stale in ("wire.json", "infra.mcap", "vehicle.mcap", "link.mcap"):   # features.mcap: a cache (its metadata)
        (out / stale).unlink(missing_ok=True)
    root = ensure_data(a.data)
    cfg = check_checkpoint(a.checkpoint, a.preset)
    pairs = load_pairs(root, split=a.split, limit=a.frames)
    if not pairs:
        raise DemoError(f"split {a.split!r} of {root} has no frames")
    convert(root, out / "converted.mcap", split=a.split, limit=a.frames, progress=False)
    from emiff_cli.link_features import close_gaps
    span_ns = close_gaps(out / "converted.mcap", out / "input.mcap") + FRAME_PERIOD_NS
    if a.infra == "precomputed":
        from emiff_cli.link_features import ensure_features
        wire, zstd = parse_wire(a.wire)
        ensure_features(out / "input.mcap", out / "features.mcap", a.checkpoint, a.preset, wire, zstd, a.infra_ms,
                        a.device, {"data": str(root), "split": a.split, "frames": str(len(pairs))})
    t0 = time.monotonic()
    r = Run(a, out, len(pairs), span_ns)
    codes, left = r.execute(child_env(a, out / "logs"))
    if "end" not in r.marks:
        raise DemoError(f"the run did not finish (exit codes {codes}); see the logs in {out / 'logs'}")
    shift = ls.stamp_shift_ns(out / "input.mcap", r.start_at_ns)
    ls.merge_recordings([out / "vehicle.mcap", out / "infra.mcap"], out / "input.mcap", out / "link.mcap", shift,
                        {"rate": a.rate, "wire": a.wire, "frames": str(len(pairs)), "checkpoint": a.checkpoint})
    sent = ls.feature_sizes(out / "infra.mcap")
    wire = json.loads((out / "wire.json").read_text()) if (out / "wire.json").is_file() else {}
    s = {"rate": a.rate, "rate_bps": link_net.parse_rate(a.rate), "queue_ms": a.queue_ms, "wire": a.wire,
         "infra": a.infra, "feature_depth": a.feature_depth, "feature_lifespan_ms": a.feature_lifespan_ms,
         "preset": cfg.preset, "variant": cfg.variant, **ls.frame_numbers(out / "link.mcap", pairs, out / "results")}
    s["feature_payload_bytes"] = float(np.mean([v[0] for v in sent.values()])) if sent else 0.0
    s["feature_message_bytes"] = float(np.mean([v[1] for v in sent.values()])) if sent else 0.0
    s.update(ls.wire_numbers(wire, r.marks, s["frames"], sent))
    s.update(infra_frame_ms=ls.infra_frame_ms(out / "infra.mcap"), left_behind=left, exit_codes=codes,
             hosts=[r.hosts.infra_ns, r.hosts.vehicle_ns], pids=r.pids(),
             wall_s=round(time.monotonic() - t0, 1), mcap=str(out / "link.mcap"))
    return s


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    if a.frames < 1:
        print(f"emiff link: --frames {a.frames}: expected >= 1", file=sys.stderr)
        return 2
    from emiff_cli import link_summary
    from emiff_core.data import DatasetError
    from replay.mcap_io import McapIOError
    try:
        s = run(a)
    except (link_net.LinkError, ValueError) as e:
        print(f"emiff link: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("emiff link: interrupted; every process, namespace and link was removed", file=sys.stderr)
        return 130
    except (DemoError, DatasetError, McapIOError, OSError) as e:
        print(f"emiff link: {e}", file=sys.stderr)
        return 1
    link_summary.print_summary(s)
    if a.json:
        print(json.dumps(s))
    return 0 if not any(s["left_behind"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
