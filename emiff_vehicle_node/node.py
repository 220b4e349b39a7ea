"""emiff_vehicle_node: vehicle camera + pose and /infrastructure/emiff/feature -> /vehicle/emiff/detections.

A thin rclpy shell (STYLE.md §9) around core.py and pairing.py. The executor (one thread) serves the
subscriptions and the pairing timer, so features keep arriving and wait_ms deadlines are kept while a
frame runs; all torch work (loading, warm-up, every frame) runs on one ModelThread (emiff_core/model_thread.py:
a model run from another thread than the one that loaded it was 1.6x slower, docs/realtime.md). Frames
leave the pairing in order and the model thread runs them in that order: exactly one detections message
per vehicle frame, stamp = vehicle image stamp.
A bad feature costs one error line and is dropped; its frame then runs vehicle-only.
"""
from __future__ import annotations

import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage
from visualization_msgs.msg import MarkerArray

from emiff_core.device import torch_threads
from emiff_core.model.detections import Detections
from emiff_core.model_thread import ModelThread
from emiff_vehicle_node import core
from emiff_vehicle_node.pairing import Pairing
from msg_codec.camera import camera_info_arrays, pose_to_T, stamp_to_ns
from msg_codec.diagnostics import Level, diagnostic_array
from msg_codec.errors import CodecError
from msg_codec.feature_frame import msg_to_frame_bytes
from msg_codec.markers import boxes_to_marker_array
from msg_codec.sync import ExactTimeSync
from msg_codec.qos import DETECTIONS, DIAGNOSTICS, FEATURE, SENSOR_SUB

NAME = "emiff_vehicle_node"
FRAME_ID = "vehicle_lidar"
# Pairing deadline check. Always on: cancelling a timer from a callback races with the multi-threaded
# executor's wait ("timer is canceled" RCLError); an idle tick costs microseconds.
TIMER_S = 0.01
PARAMS = {"checkpoint": "", "preset": "", "device": "cpu", "fast": True, "bf16": False, "threads": 0,
          "max_age_ms": 200.0, "wait_ms": 300.0,
          "sync_queue": 10, "image_topic": "/vehicle/camera/image/compressed",
          "camera_info_topic": "/vehicle/camera/camera_info", "camera_pose_topic": "/vehicle/camera/pose",
          "pose_topic": "/vehicle/pose", "feature_topic": "/infrastructure/emiff/feature",
          "detections_topic": "/vehicle/emiff/detections", "diagnostics_topic": "/diagnostics"}


class VehicleNode(Node):
    def __init__(self):
        super().__init__(NAME)
        p = {k: self.declare_parameter(k, v).value for k, v in PARAMS.items()}
        self.threads = torch_threads(p["threads"])
        load = lambda: core.load_model(p["checkpoint"], p["preset"], p["device"], fast=p["fast"],  # noqa: E731
                                       warm=True, bf16=p["bf16"])
        self.worker = ModelThread(load, name="vehicle-model", threads=self.threads)
        self.cfg = self.worker.model[0]
        self.sync = ExactTimeSync(("image", "info", "cam_pose", "pose"), queue_size=p["sync_queue"])
        self.pairing = Pairing(p["max_age_ms"], p["wait_ms"])
        self.counts = {"frames_fused": 0, "frames_vehicle_only": 0, "bad_features": 0}
        self.io_s = self.compute_s = self.model_s = 0.0   # seconds in io / compute callbacks, in the model call
        self.det_pub = self.create_publisher(MarkerArray, p["detections_topic"], DETECTIONS)
        self.diag = self.create_publisher(DiagnosticArray, p["diagnostics_topic"], DIAGNOSTICS)
        self.create_timer(TIMER_S, self.tick)
        self.create_subscription(CompressedImage, p["feature_topic"], self.on_feature, FEATURE)
        for key, cls, topic in (("info", CameraInfo, p["camera_info_topic"]), ("cam_pose", PoseStamped, p["camera_pose_topic"]),
                                ("pose", PoseStamped, p["pose_topic"]), ("image", CompressedImage, p["image_topic"])):
            self.create_subscription(cls, topic, lambda msg, key=key: self.on_input(key, msg), SENSOR_SUB)
        self.get_logger().info(f"ready: preset {self.cfg.preset} variant {self.cfg.variant} on {p['device']} "
                               f"(fast {p['fast']}, bf16 {p['bf16']}, {self.threads} threads), "
                               f"max_age_ms {p['max_age_ms']} wait_ms {p['wait_ms']}; -> {p['detections_topic']}")

    def on_input(self, key: str, msg) -> None:
        t0 = time.perf_counter()
        done = self.sync.add(key, stamp_to_ns(msg.header.stamp), msg)
        for stamp, had in self.sync.last_dropped:
            self.get_logger().warning(f"dropped incomplete vehicle frame at stamp {stamp} (had {', '.join(had)}; "
                                      f"{self.sync.dropped} dropped so far)")
        if done is not None:
            self.pairing.add_frame(done, done.stamp_ns, time.monotonic_ns())
            self.release()
        self.io_s += time.perf_counter() - t0

    def on_feature(self, msg: CompressedImage) -> None:
        t0 = time.perf_counter()
        try:
            feature = core.decode_feature(msg_to_frame_bytes(msg), self.cfg)
        except (CodecError, core.FeatureMismatch) as e:
            self.counts["bad_features"] += 1
            self.io_s += time.perf_counter() - t0
            self.get_logger().error(f"bad feature message (stamp {stamp_to_ns(msg.header.stamp)}, {len(msg.data)} B, "
                                    f"format {msg.format!r}) dropped: {type(e).__name__}: {e}")
            return
        self.pairing.add_feature(feature.stamp_ns, feature)
        self.release()
        self.io_s += time.perf_counter() - t0

    def tick(self) -> None:
        self.worker.check()      # a bug that stopped the model thread ends the process (traceback), no hang
        self.release()

    def release(self) -> None:
        """Hand decided frames to the model thread, in order (executor thread: inputs and the timer)."""
        if self.pairing.waiting():
            for job in self.pairing.ready(time.monotonic_ns()):
                self.worker.submit(self.run, job)

    def destroy_node(self) -> None:
        self.worker.close()      # finish the frame in flight before the publishers go
        super().destroy_node()

    def run(self, loaded, job) -> None:
        """One frame on the model thread: run_vehicle, detections, diagnostics."""
        t0 = time.perf_counter()
        m, feature = job.frame, job.feature
        try:
            K, _, _, _ = camera_info_arrays(m["info"])
            inp = core.VehicleInput(bytes(m["image"].data), K, pose_to_T(m["cam_pose"]), pose_to_T(m["pose"]), m.stamp_ns)
            out = core.run_vehicle(self.cfg, loaded[1], inp, feature)
            dets, values = out.detections, dict(out.timings_ms)
        except (CodecError, ValueError, RuntimeError) as e:  # one bad frame: publish no boxes, stay up
            self.get_logger().error(f"vehicle frame at stamp {m.stamp_ns} failed: {type(e).__name__}: {e}")
            dets, values, feature = Detections.empty(), {"error": f"{type(e).__name__}: {e}"}, None
        self.det_pub.publish(boxes_to_marker_array(dets.boxes, dets.scores, m.stamp_ns, FRAME_ID, ns="car"))
        fused = feature is not None
        self.compute_s += time.perf_counter() - t0
        self.counts["frames_fused" if fused else "frames_vehicle_only"] += 1
        self.model_s += values.get("model_ms", 0.0) / 1e3
        values.update(fused=int(fused), reason=job.reason, waited_ms=job.waited_ns / 1e6, boxes=len(dets),
                      feature_stamp_ns=feature.stamp_ns if fused else -1,
                      feature_age_ms=(m.stamp_ns - feature.stamp_ns) / 1e6 if fused else -1.0,
                      feature_payload_bytes=feature.payload_bytes if fused else 0,
                      feature_frame_bytes=feature.frame_bytes if fused else 0, dropped=self.sync.dropped,
                      frame_ms=1e3 * (time.perf_counter() - t0), io_s=self.io_s, compute_s=self.compute_s,
                      model_s=self.model_s, **self.counts)
        t_diag = time.perf_counter()
        self.diag.publish(diagnostic_array(m.stamp_ns, NAME, Level.OK if fused else Level.WARN,
                                           "fused" if fused else "vehicle-only", values, FRAME_ID))
        self.io_s += time.perf_counter() - t_diag   # this diagnostics message: in the next frame's io_s
