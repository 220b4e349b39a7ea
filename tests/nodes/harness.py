"""Test harness for the node tests: the test's own ROS participant (`Bus`) and node processes.

The Bus runs in the pytest process on the test's domain (its own rclpy Context, no signal handlers):
it publishes a pair's replay messages as the raw CDR bytes of the MCAP (as `emiff replay` does), can
publish arbitrary feature messages, and collects detections, diagnostics and features with receive times.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from msg_codec import topics
from msg_codec.topics import DETECTIONS, DIAGNOSTICS, FEATURE  # noqa: F401  (the tests import them from here)

REPO = Path(__file__).resolve().parents[2]
N_PAIRS, FRAMES_PER_SCENE, SEED = 10, 5, 11     # the session data set (conftest.py): two scenes of five pairs, far apart
INFRA_INPUTS = [topics.INFRA_IMAGE, topics.INFRA_INFO, topics.INFRA_CAM_POSE]
VEHICLE_INPUTS = [topics.VEHICLE_IMAGE, topics.VEHICLE_INFO, topics.VEHICLE_CAM_POSE, topics.VEHICLE_POSE]


@dataclass
class Received:
    recv_ns: int
    stamp_ns: int
    msg: object


def pairs_of(mcap: Path) -> list[list]:
    """The converter's messages grouped per pair (MCAP sequence = pair index), file order."""
    from replay.mcap_io import iter_raw
    groups = defaultdict(list)
    for m in iter_raw(mcap):
        groups[m.sequence].append(m)
    return [groups[k] for k in sorted(groups)]


class Bus:
    def __init__(self, env: dict[str, str], mcap: Path | None = None, pub_qos=None):
        """pub_qos: the QoS of the replay-topic publishers (default: what `emiff replay` offers)."""
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import CompressedImage
        from visualization_msgs.msg import MarkerArray
        from replay.convert import TOPIC_TYPES
        from replay.mcap_io import msg_class
        from ros_runtime.qos import DETECTIONS as DET_QOS, DIAGNOSTICS as DIAG_QOS, FEATURE as FEAT_QOS, REPLAY_PUB
        for key in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE"):
            os.environ[key] = env[key]  # read by rcl / Fast DDS when the participant is made
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=int(env["ROS_DOMAIN_ID"]), signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("test_bus", context=self.ctx)
        self.pubs = {t: self.node.create_publisher(msg_class(ty), t, pub_qos or REPLAY_PUB) for t, ty in TOPIC_TYPES.items()}
        self.feature_pub = self.node.create_publisher(CompressedImage, FEATURE, FEAT_QOS)
        self.cond = threading.Condition()
        self.got: dict[str, list[Received]] = defaultdict(list)
        self.subs = {topic: self.node.create_subscription(cls, topic, lambda msg, topic=topic: self._on(topic, msg), qos)
                     for topic, cls, qos in ((DETECTIONS, MarkerArray, DET_QOS), (DIAGNOSTICS, DiagnosticArray, DIAG_QOS),
                                             (FEATURE, CompressedImage, FEAT_QOS))}
        self.pairs = pairs_of(mcap) if mcap is not None else []
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _on(self, topic: str, msg) -> None:
        from replay.mcap_io import message_stamp_ns
        with self.cond:
            self.got[topic].append(Received(time.time_ns(), message_stamp_ns(msg), msg))
            self.cond.notify_all()

    def publish_pair(self, k: int, sides=("infrastructure", "vehicle")) -> int:
        """Publish pair k's messages of the given sides, infrastructure first; returns the vehicle stamp."""
        msgs = self.pairs[k]
        for side in sides:
            for m in msgs:
                if m.topic.startswith(f"/{side}/"):
                    self.pubs[m.topic].publish(m.data)
        return next(m.log_time_ns for m in msgs if m.topic.startswith("/vehicle/camera/image"))

    def infra_stamp(self, k: int) -> int:
        return next(m.log_time_ns for m in self.pairs[k] if m.topic.startswith("/infrastructure/camera/image"))

    def wait_for(self, pred, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not pred():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(min(left, 0.1))
        return True

    def wait_count(self, topic: str, n: int, timeout_s: float = 60.0, name: str | None = None) -> list[Received]:
        """Until `n` messages on topic (diagnostics: of status `name`); returns them all."""
        def sel():
            items = self.got[topic]
            return [r for r in items if name is None or any(s.name == name for s in r.msg.status)]
        assert self.wait_for(lambda: len(sel()) >= n, timeout_s), f"{topic}: {len(sel())} of {n} messages"
        return sel()

    def wait_matched(self, topics: list[str], timeout_s: float = 60.0) -> None:
        """Until each of our publishers on `topics` has a matched reader. (A killed reader stays matched until
        its DDS lease runs out, so after a restart this proves nothing: see `until_feature`.)"""
        pubs = [self.feature_pub if t == FEATURE else self.pubs[t] for t in topics]
        deadline = time.monotonic() + timeout_s
        while any(p.get_subscription_count() == 0 for p in pubs):
            assert time.monotonic() < deadline, f"no reader on {[p.topic_name for p in pubs if not p.get_subscription_count()]}"
            time.sleep(0.05)

    def wait_writers(self, topics: list[str], timeout_s: float = 60.0) -> None:
        """Until each of our subscriptions on `topics` has a matched writer (nothing published is missed)."""
        deadline = time.monotonic() + timeout_s
        while any(self.subs[t].get_publisher_count() == 0 for t in topics):
            assert time.monotonic() < deadline, f"no writer on {[t for t in topics if not self.subs[t].get_publisher_count()]}"
            time.sleep(0.05)

    def until_feature(self, k: int, tries: int = 6, each_s: float = 20.0, quiet_s: float = 2.0) -> None:
        """Publish pair k's infrastructure side until a feature comes back: an infrastructure node is then up
        (matched on all three inputs, model warm: a fresh process's first inference is the slowest). Then wait
        until no more features come for quiet_s, so that no retried frame is still queued in the node."""
        for _ in range(tries):
            n = len(self.got[FEATURE])
            self.publish_pair(k, sides=("infrastructure",))
            if self.wait_for(lambda: len(self.got[FEATURE]) > n, each_s):
                break
        else:
            raise AssertionError(f"no feature after {tries} tries of pair {k}")
        while True:
            n = len(self.got[FEATURE])
            if not self.wait_for(lambda: len(self.got[FEATURE]) > n, quiet_s):
                return

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.ctx.try_shutdown()


def vehicle_diag(r: Received):
    """The vehicle node's status in a received /diagnostics message, typed (FrameDiagnostics)."""
    from msg_codec.diagnostics import VEHICLE_NODE, read_frame_diagnostics
    d = read_frame_diagnostics(r.msg, VEHICLE_NODE)
    assert d is not None, f"no {VEHICLE_NODE} status in {r.msg}"
    return d


def start_node(kind: str, env: dict[str, str], log: Path, params: dict, ros_args: tuple[str, ...] = ()) -> subprocess.Popen:
    """`python -m emiff_{kind}_node --ros-args [ros_args] -p k:=v ...`, stdout+stderr to `log`, its own session.
    The nodes read RELIABLE here unless `sensor_qos` is given: a test publishes each input once and counts on
    it (a BEST_EFFORT reader drops what arrives before it has matched the writer; tests/nodes/test_deploy.py)."""
    params = {"sensor_qos": "reliable", **params}
    args = [a for k, v in params.items() for a in ("-p", f"{k}:={str(v).lower() if isinstance(v, bool) else v}")]
    with open(log, "ab") as out:
        return subprocess.Popen([sys.executable, "-m", f"emiff_{kind}_node", "--ros-args", *ros_args, *args], env=env,
                                cwd=REPO, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)


def lockstep_replay(mcap: Path, env: dict[str, str], log: Path):
    """`emiff replay` of every input topic of `mcap` in lock-step with the detections (the next pair is
    played once the previous pair's detections are out), as an emiff_cli.launch.Proc to run."""
    from emiff_cli.launch import Proc
    from replay.convert import GT_BOXES, TOPIC_TYPES
    inputs = [t for t in TOPIC_TYPES if t != GT_BOXES]
    return Proc("replay", [sys.executable, "-m", "emiff_cli", "replay", str(mcap), "--topics", *inputs,
                           "--lock-step", DETECTIONS, "--rate", "1000", "--wait-subscribers", "120",
                           "--lock-timeout", "120"], env, log)


def wait_for_line(path: Path, text: str, timeout_s: float, alive=None) -> bool:
    """True once `text` appears in the log file `path` (a child's readiness line), False on timeout or when
    `alive()` turns False."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if Path(path).is_file() and text in Path(path).read_text(errors="replace"):
            return True
        if alive is not None and not alive():
            return False
        time.sleep(0.1)   # polling a log file: the child gives no other signal
    return False


def wait_ready(proc: subprocess.Popen, log: Path, timeout_s: float = 120.0) -> None:
    ok = wait_for_line(log, "]: ready:", timeout_s, alive=lambda: proc.poll() is None)
    assert ok, f"node did not start (rc {proc.poll()}):\n{log.read_text(errors='replace')[-3000:]}"


def stop(proc: subprocess.Popen, timeout_s: float = 30.0) -> int:
    """SIGINT (a clean Ctrl-C) and the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise AssertionError(f"pid {proc.pid} ignored SIGINT for {timeout_s} s")


def assert_same_boxes(got_boxes: np.ndarray, got_scores: np.ndarray, want, what: str) -> None:
    """Online (from the MarkerArray) vs offline Detections: same count, order, boxes within 1e-4."""
    assert len(got_scores) == len(want.scores), f"{what}: {len(got_scores)} boxes online, {len(want.scores)} offline"
    np.testing.assert_allclose(got_boxes[:, :6], want.boxes[:, :6], atol=1e-4, err_msg=what)
    dyaw = (got_boxes[:, 6] - want.boxes[:, 6] + np.pi) % (2 * np.pi) - np.pi   # markers wrap yaw to [-pi, pi)
    np.testing.assert_allclose(dyaw, 0.0, atol=1e-4, err_msg=f"{what}: yaw")
    np.testing.assert_allclose(got_scores, want.scores, atol=1e-4, err_msg=what)
