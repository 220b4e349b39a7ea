"""emiff_infra_node: /infrastructure/camera/{image/compressed, camera_info, pose} -> /infrastructure/emiff/feature.

A thin rclpy shell (STYLE.md §9) around core.py: exact-time pairing of the three inputs (msg_codec.sync),
InfraHalf, the msg_codec frame (ARCHITECTURE.md §3). Stamp of the feature = infrastructure image stamp.

    python -m emiff_infra_node --ros-args -p checkpoint:=CK.pt -p preset:=lite -p device:=cpu -p wire:=fp32
"""
from __future__ import annotations

import time

from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage

import torch
from diagnostic_msgs.msg import DiagnosticArray
from emiff_core.device import torch_threads
from emiff_infra_node import core
from msg_codec.camera import camera_info_arrays, pose_to_T, stamp_to_ns
from msg_codec.diagnostics import Level, diagnostic_array
from msg_codec.errors import CodecError
from msg_codec.feature_frame import frame_to_msg
from msg_codec.sync import ExactTimeSync
from msg_codec.qos import DIAGNOSTICS, FEATURE, SENSOR_SUB

NAME = "emiff_infra_node"
FRAME_ID = "infrastructure_camera"
PARAMS = {"checkpoint": "", "preset": "", "device": "cpu", "fast": True, "bf16": False, "threads": 0,
          "wire": "fp32", "zstd": False,
          "sync_queue": 10, "image_topic": "/infrastructure/camera/image/compressed",
          "camera_info_topic": "/infrastructure/camera/camera_info", "pose_topic": "/infrastructure/camera/pose",
          "feature_topic": "/infrastructure/emiff/feature", "diagnostics_topic": "/diagnostics"}


class InfraNode(Node):
    def __init__(self):
        super().__init__(NAME)
        p = {k: self.declare_parameter(k, v).value for k, v in PARAMS.items()}
        self.threads = torch_threads(p["threads"])
        torch.set_num_threads(self.threads)
        self.wire = core.parse_wire(p["wire"], p["zstd"])
        # loaded, warmed up and run on this thread, the executor's only one (emiff_core/model_thread.py: why)
        self.cfg, self.model = core.load_model(p["checkpoint"], p["preset"], p["device"], fast=p["fast"],
                                               warm=True, bf16=p["bf16"])
        self.sync = ExactTimeSync(("image", "info", "pose"), queue_size=p["sync_queue"])
        self.seq = 0
        self.busy_s = 0.0    # time inside callbacks, and inside the model call
        self.model_s = 0.0
        self.io_s = 0.0      # callbacks that completed no frame (camera_info, pose) and diagnostics messages, as the
        # vehicle node's io_s: bench/bench_nodes.py adds the difference between two frames to the frame's callback
        self.pub = self.create_publisher(CompressedImage, p["feature_topic"], FEATURE)
        self.diag = self.create_publisher(DiagnosticArray, p["diagnostics_topic"], DIAGNOSTICS)
        for key, cls, topic in (("info", CameraInfo, p["camera_info_topic"]), ("pose", PoseStamped, p["pose_topic"]),
                                ("image", CompressedImage, p["image_topic"])):
            self.create_subscription(cls, topic, lambda msg, key=key: self.on_input(key, msg), SENSOR_SUB)
        self.get_logger().info(f"ready: preset {self.cfg.preset} variant {self.cfg.variant} wire {self.wire.format} "
                               f"on {p['device']} (fast {p['fast']}, bf16 {p['bf16']}, {self.threads} threads); "
                               f"{p['image_topic']} -> {p['feature_topic']}")

    def on_input(self, key: str, msg) -> None:
        t0 = time.perf_counter()
        done = self.sync.add(key, stamp_to_ns(msg.header.stamp), msg)
        for stamp, had in self.sync.last_dropped:
            self.get_logger().warning(f"dropped incomplete frame at stamp {stamp} (had {', '.join(had)}; "
                                      f"{self.sync.dropped} dropped so far)")
        if done is not None:
            self.on_frame(done, t0)
        else:
            self.io_s += time.perf_counter() - t0
        self.busy_s += time.perf_counter() - t0

    def on_frame(self, m, t0: float) -> None:
        try:
            K, _, w, h = camera_info_arrays(m["info"])
            inp = core.InfraInput(bytes(m["image"].data), K, (w, h), pose_to_T(m["pose"]), m.stamp_ns)
            out = core.run_infra(self.cfg, self.model, inp, self.seq, self.wire)
        except (CodecError, ValueError) as e:  # a bad camera message or image: skip the frame, stay up
            self.get_logger().error(f"frame at stamp {m.stamp_ns} skipped: {type(e).__name__}: {e}")
            return
        self.pub.publish(frame_to_msg(out.frame, m.stamp_ns, FRAME_ID, self.wire.format))
        self.seq += 1
        self.model_s += out.model_ms / 1e3
        values = {**out.timings_ms, "payload_bytes": out.payload_bytes, "frame_bytes": len(out.frame),
                  "seq": self.seq - 1, "dropped": self.sync.dropped, "frame_ms": 1e3 * (time.perf_counter() - t0),
                  "busy_s": self.busy_s, "model_s": self.model_s, "io_s": self.io_s}
        t_diag = time.perf_counter()
        self.diag.publish(diagnostic_array(m.stamp_ns, NAME, Level.OK, "feature sent", values, FRAME_ID))
        self.io_s += time.perf_counter() - t_diag   # this diagnostics message: in the next frame's io_s
