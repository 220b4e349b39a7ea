"""emiff_vehicle_node: vehicle camera + pose and /infrastructure/emiff/feature -> /vehicle/emiff/detections.

A thin rclpy shell (STYLE.md §9) around core.py and pairing.py. Two callback groups on a 2-thread executor:
`io` (subscriptions, the pairing timer: short) and `compute` (the model), so features keep arriving and
wait_ms deadlines are kept while a frame runs; frames leave the pairing in order and the compute callback
runs them in that order: one detections message per complete vehicle frame while the model keeps up, stamp =
vehicle image stamp; under overload frames are dropped and counted (frames_dropped, docs/reliability.md).
A bad feature costs one error line and is dropped; its frame then runs vehicle-only. Any failure while handling
one input or one frame costs that frame (error lines are rate-limited, with a count): a frame that fails
(undecodable image, insane camera or pose, a model exception) still gets its detections message (no boxes) and
an ERROR status in /diagnostics (`frames_failed`), never a vehicle-only one.
"""
from __future__ import annotations

import time
from collections import deque

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.qos import QoSProfile
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage
from visualization_msgs.msg import MarkerArray

from emiff_core.model.detections import Detections
from emiff_vehicle_node import core
from emiff_vehicle_node.pairing import Pairing
from msg_codec.camera import camera_info_arrays, pose_to_T, stamp_to_ns
from msg_codec.diagnostics import Level, diagnostic_array
from msg_codec.feature_frame import msg_to_frame_bytes
from msg_codec.markers import boxes_to_marker_array
from msg_codec.sync import ExactTimeSync
from msg_codec.qos import DETECTIONS, DIAGNOSTICS, FEATURE, SENSOR_SUB
from msg_codec.rate_log import RateLimitedLog

NAME = "emiff_vehicle_node"
FRAME_ID = "vehicle_lidar"
# Pairing deadline check. Always on: cancelling a timer from a callback races with the multi-threaded
# executor's wait ("timer is canceled" RCLError); an idle tick costs microseconds.
TIMER_S = 0.01
# Frames decided by the pairing and waiting for the model. Beyond this many the oldest is dropped (no detections
# message for it), counted in /diagnostics frames_dropped_overload: memory and latency stay bounded under a burst.
JOBS_MAX = 8
INPUT_DEPTH = 100   # samples each input subscription holds (10 s of frames at 10 Hz)
PARAMS = {"checkpoint": "", "preset": "", "device": "cpu", "max_age_ms": 200.0, "wait_ms": 300.0, "threads": 0,
          "sync_queue": 10, "image_topic": "/vehicle/camera/image/compressed",
          "camera_info_topic": "/vehicle/camera/camera_info", "camera_pose_topic": "/vehicle/camera/pose",
          "pose_topic": "/vehicle/pose", "feature_topic": "/infrastructure/emiff/feature",
          "detections_topic": "/vehicle/emiff/detections", "diagnostics_topic": "/diagnostics",
          # '' = accept unsigned features; else comma-separated public key files: only features signed by one of
          # them, not older than replay_window_ms behind the newest from that key, each stamp once
          "trusted_keys": "", "replay_window_ms": 2000.0}


class VehicleNode(Node):
    def __init__(self):
        super().__init__(NAME)
        p = {k: self.declare_parameter(k, v).value for k, v in PARAMS.items()}
        if p["threads"] > 0:
            import torch
            torch.set_num_threads(p["threads"])
        self.cfg, self.model = core.load_model(p["checkpoint"], p["preset"], p["device"])
        self.sync = ExactTimeSync(("image", "info", "cam_pose", "pose"), queue_size=p["sync_queue"])
        self.pairing = Pairing(p["max_age_ms"], p["wait_ms"])
        self.jobs: deque = deque()
        self.verifier = core.load_verifier(p["trusted_keys"], p["replay_window_ms"])
        self.errors = RateLimitedLog(self.get_logger().error)
        self.warnings = RateLimitedLog(self.get_logger().warning)
        self.counts = {"frames_fused": 0, "frames_vehicle_only": 0, "frames_failed": 0, "bad_features": 0,
                       "bad_inputs": 0, "frames_dropped_overload": 0}
        self.io_s = self.compute_s = self.model_s = 0.0   # seconds in io / compute callbacks, in the model call
        io, compute = MutuallyExclusiveCallbackGroup(), MutuallyExclusiveCallbackGroup()
        self.det_pub = self.create_publisher(MarkerArray, p["detections_topic"], DETECTIONS)
        self.diag = self.create_publisher(DiagnosticArray, p["diagnostics_topic"], DIAGNOSTICS)
        self.kick = self.create_guard_condition(self.on_compute, compute)
        self.create_timer(TIMER_S, self.release, io)
        self.create_subscription(CompressedImage, p["feature_topic"], self.on_feature, FEATURE, callback_group=io)
        # A burst is held in the readers (INPUT_DEPTH samples per topic) rather than overwritten there; what the
        # middleware still loses (a writer's history overrun) is reported by the message_lost event and counted.
        inputs = QoSProfile(history=SENSOR_SUB.history, depth=INPUT_DEPTH, reliability=SENSOR_SUB.reliability,
                            durability=SENSOR_SUB.durability)
        self.lost = {"image": 0, "info": 0, "cam_pose": 0, "pose": 0}
        for key, cls, topic in (("info", CameraInfo, p["camera_info_topic"]), ("cam_pose", PoseStamped, p["camera_pose_topic"]),
                                ("pose", PoseStamped, p["pose_topic"]), ("image", CompressedImage, p["image_topic"])):
            events = SubscriptionEventCallbacks(message_lost=lambda info, key=key: self.on_lost(key, info))
            self.create_subscription(cls, topic, lambda msg, key=key: self.on_input(key, msg), inputs,
                                     callback_group=io, event_callbacks=events)
        self.get_logger().info(f"ready: preset {self.cfg.preset} variant {self.cfg.variant} on {p['device']}, "
                               f"max_age_ms {p['max_age_ms']} wait_ms {p['wait_ms']}; -> {p['detections_topic']}")

    def on_lost(self, key: str, info) -> None:
        """The middleware reports messages of one input topic it could not deliver (frames_lost_dds: images)."""
        self.lost[key] += int(info.total_count_change)
        self.warnings("lost", f"{info.total_count_change} message(s) on input {key} lost before delivery "
                              f"({self.lost[key]} so far)")

    def on_input(self, key: str, msg) -> None:
        t0 = time.perf_counter()
        try:
            self._on_input(key, msg)
        except Exception as e:  # noqa: BLE001 - any failure on one input costs that input, never the process
            self.counts["bad_inputs"] += 1
            self.errors("input", f"input on {key} dropped ({self.counts['bad_inputs']} so far): {type(e).__name__}: {e}")
        self.io_s += time.perf_counter() - t0

    def _on_input(self, key: str, msg) -> None:
        done = self.sync.add(key, stamp_to_ns(msg.header.stamp), msg)
        for stamp, had in self.sync.last_dropped:
            self.warnings("dropped", f"dropped incomplete vehicle frame at stamp {stamp} (had {', '.join(had)}; "
                                      f"{self.sync.dropped} dropped so far)")
        if done is not None:
            self.pairing.add_frame(done, done.stamp_ns, time.monotonic_ns())
            self.release()

    def on_feature(self, msg: CompressedImage) -> None:
        t0 = time.perf_counter()
        try:
            feature = core.decode_feature_msg(msg.format, msg_to_frame_bytes(msg), self.cfg, self.verifier)
        except Exception as e:  # noqa: BLE001 - CodecError, FeatureMismatch, SignatureError, or anything else
            self.counts["bad_features"] += 1
            self.io_s += time.perf_counter() - t0
            self.errors("feature", f"bad feature message (stamp {stamp_to_ns(msg.header.stamp)}, {len(msg.data)} B, "
                                   f"format {msg.format!r}) dropped ({self.counts['bad_features']} so far): "
                                   f"{type(e).__name__}: {e}")
            return
        self.pairing.add_feature(feature.stamp_ns, feature)
        self.release()
        self.io_s += time.perf_counter() - t0

    def release(self) -> None:
        """Move decided frames to the compute queue (io group: from the inputs and the timer)."""
        if self.pairing.waiting():
            self.jobs.extend(self.pairing.ready(time.monotonic_ns()))
            while len(self.jobs) > JOBS_MAX:
                try:
                    old = self.jobs.popleft()       # the compute thread may have taken it meanwhile
                except IndexError:
                    break
                self.counts["frames_dropped_overload"] += 1
                self.warnings("overload", f"vehicle frame at stamp {old.stamp_ns} dropped: {JOBS_MAX} frames wait "
                                          f"for the model ({self.counts['frames_dropped_overload']} dropped so far)")
            if self.jobs:
                self.kick.trigger()

    def on_compute(self) -> None:
        while self.jobs:
            job = self.jobs.popleft()
            try:
                self.run(job)
            except Exception as e:  # noqa: BLE001 - e.g. boxes a marker cannot carry: this frame, not the node
                self.counts["frames_failed"] += 1
                self.errors("publish", f"vehicle frame at stamp {job.frame.stamp_ns}: output failed: "
                                       f"{type(e).__name__}: {e}")

    def run(self, job) -> None:
        t0 = time.perf_counter()
        m, feature = job.frame, job.feature
        try:
            K, _, _, _ = camera_info_arrays(m["info"])
            inp = core.VehicleInput(bytes(m["image"].data), K, pose_to_T(m["cam_pose"]), pose_to_T(m["pose"]), m.stamp_ns)
            out = core.run_vehicle(self.cfg, self.model, inp, feature)
            dets, values = out.detections, dict(out.timings_ms)
            failed = None
        except Exception as e:  # noqa: BLE001 - bad input or a model crash: this frame fails, the node stays up
            failed = f"{type(e).__name__}: {e}"
            self.errors("frame", f"vehicle frame at stamp {m.stamp_ns} failed ({self.counts['frames_failed'] + 1} "
                                 f"so far): {failed}")
            dets, values, feature = Detections.empty(), {"error": failed}, None
        self.det_pub.publish(boxes_to_marker_array(dets.boxes, dets.scores, m.stamp_ns, FRAME_ID, ns="car"))
        fused = feature is not None
        self.compute_s += time.perf_counter() - t0
        self.counts["frames_failed" if failed else "frames_fused" if fused else "frames_vehicle_only"] += 1
        self.model_s += values.get("model_ms", 0.0) / 1e3
        values.update(fused=int(fused), reason=job.reason, waited_ms=job.waited_ns / 1e6, boxes=len(dets),
                      feature_stamp_ns=feature.stamp_ns if fused else -1,
                      feature_age_ms=(m.stamp_ns - feature.stamp_ns) / 1e6 if fused else -1.0,
                      feature_payload_bytes=feature.payload_bytes if fused else 0,
                      feature_frame_bytes=feature.frame_bytes if fused else 0, dropped=self.sync.dropped,
                      frames_lost_dds=self.lost["image"],
                      frames_dropped=self.sync.dropped + self.counts["frames_dropped_overload"] + self.lost["image"],
                      queue_jobs=len(self.jobs), sync_pending=self.sync.pending(),
                      frame_ms=1e3 * (time.perf_counter() - t0), io_s=self.io_s, compute_s=self.compute_s,
                      model_s=self.model_s, **self.counts)
        t_diag = time.perf_counter()
        level, text = ((Level.ERROR, "error") if failed else (Level.OK, "fused") if fused
                       else (Level.WARN, "vehicle-only"))
        self.diag.publish(diagnostic_array(m.stamp_ns, NAME, level, text, values, FRAME_ID))
        self.io_s += time.perf_counter() - t_diag   # this diagnostics message: in the next frame's io_s
