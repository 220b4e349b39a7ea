"""emiff_infra_node: infrastructure camera (image, camera_info, pose) -> infrastructure/emiff/feature.

A thin rclpy shell around core.py. The roadside camera is static in `world`: each image is run with the
latest camera_info and the latest camera pose received (a driver's camera_info at every image, a pose
published once or now and then). An image that comes before either (the three topics are matched and
delivered independently, so the first image can overtake its camera_info) is held, the newest one only,
and run as soon as both have arrived; an older held image it replaces is skipped with one log line.
Stamp of the feature = infrastructure image stamp. Topic names are relative (`-r __ns:=/rsu7` moves them).
`wire:=boxes` (late fusion, boxes.py): an inf_only checkpoint's boxes instead of the feature, on the same
topic; the node then also subscribes to the vehicle pose, and an image waits (held) for the pose sample
nearest its stamp (pose_wait_ms at most).

    python -m emiff_infra_node --ros-args -p checkpoint:=CK.pt -p preset:=lite -p device:=cpu -p wire:=fp32
"""
from __future__ import annotations

import time
from collections import deque

import torch
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage

from emiff_core.device import torch_threads
from emiff_infra_node import boxes, core
from msg_codec.camera import camera_info_arrays, camera_info_r, join_camera, pose_to_T, stamp_to_ns
from msg_codec.diagnostics import INFRA_NODE, InfraFrameStatus
from msg_codec.errors import CodecError
from msg_codec import topics
from msg_codec.box_frame import BOXES_FORMAT
from msg_codec.feature_frame import frame_to_msg
from ros_runtime.params import Param, ParamError, at_least, declare, watch
from ros_runtime.qos import DIAGNOSTICS, FEATURE_PUB, SENSOR_QOS, SENSOR_QOS_PARAM
from msg_codec.quantize import WireSetting
from ros_runtime.rate_log import RateLimitedLog

NAME = INFRA_NODE
TOPICS = {k: topics.relative(v) for k, v in {
    "image": topics.INFRA_IMAGE, "info": topics.INFRA_INFO, "pose": topics.INFRA_CAM_POSE, "feature": topics.FEATURE,
    "vehicle_pose": topics.VEHICLE_POSE, "diagnostics": topics.DIAGNOSTICS}.items()}
BOXES = "boxes"      # the wire value of late fusion
HOLD_TICK_S = 0.01   # while an image waits for its vehicle pose (wire boxes), pose_wait_ms is checked this often
PARAMS = (
    Param("checkpoint", "", "checkpoint file; '' = the shipped lite checkpoint"),
    Param("preset", "", "'' = the checkpoint's; otherwise must equal it"),
    Param("device", "cpu", "torch device: cpu, cuda, cuda:1"),
    Param("wire", "fp32", "feature encoding on the link; boxes = late fusion: an inf_only checkpoint's boxes "
          "(set at start only)", runtime=True, choices=WireSetting.NAMES + (BOXES,)),
    Param("zstd", False, "lossless zstd on the tensor payload", runtime=True),
    Param("fast", True, "the exact fast path (BN folding, channels_last, jit; equal to eager within 1e-4)"),
    Param("bf16", False, "conv-heavy modules in bf16: faster, NOT exact (docs/realtime.md); needs fast"),
    Param("threads", 0, "torch intra-op threads, 0 = every core this process may use", at_least(0)),
    SENSOR_QOS_PARAM,
    Param("frame_id", "infrastructure_camera", "frame of the feature message (the roadside camera)"),
    Param("sign_key", "", "'' = unsigned frames; a private key file of `emiff keygen`: every frame signed "
          "(Ed25519, docs/reliability.md)"),
    Param("pose_wait_ms", 100.0, "wire boxes: how long an image waits for the vehicle pose nearest its stamp",
          at_least(0.0)),
    Param("max_pose_age_ms", 200.0, "wire boxes: a vehicle pose further than this from the image stamp is not "
          "used (the frame is skipped)", at_least(0.0)),
)


class InfraNode(Node):
    def __init__(self):
        super().__init__(NAME)
        try:
            p = declare(self, PARAMS)
        except ParamError as e:
            raise core.SetupError(str(e)) from None
        self.threads = torch_threads(p["threads"])
        torch.set_num_threads(self.threads)
        self.wire_params = {"wire": p["wire"], "zstd": p["zstd"]}
        self.boxes = p["wire"] == BOXES
        self.wire = None if self.boxes else core.parse_wire(p["wire"], p["zstd"])
        self.frame_id = p["frame_id"]
        self.signer = core.load_signer(p["sign_key"])
        self.errors = RateLimitedLog(self.get_logger().error)     # 10 lines at once, then one per second
        self.frames_failed = 0
        # loaded, warmed up and run on this thread, the executor's only one (emiff_core/model_thread.py: why)
        if self.boxes:
            if p["bf16"]:
                raise core.SetupError("parameter bf16: not available with wire boxes (its detector runs exact)")
            self.det = boxes.load_detector(p["checkpoint"], p["preset"], p["device"], fast=p["fast"], warm=True)
            self.cfg, self.model = self.det.cfg, self.det.infra
        else:
            self.cfg, self.model = core.load_model(p["checkpoint"], p["preset"], p["device"], fast=p["fast"],
                                                   warm=True, bf16=p["bf16"])
        self.vehicle_poses: deque = deque(maxlen=100)     # wire boxes: (stamp_ns, T_world<-vehicle_lidar)
        self.pose_wait_ns = int(p["pose_wait_ms"] * 1e6)
        self.max_pose_age_ns = int(p["max_pose_age_ms"] * 1e6)
        self.held_since = 0       # monotonic ns when the held image arrived
        self.info = None          # (K, (w, h), S) of the latest camera_info (S: its r, the non-rigid residual)
        self.T_world_cam = None   # the latest camera pose
        self.seq = 0
        self.skipped = 0
        self.held = None          # the newest image that came before camera_info and pose (run when both are in)
        self.busy_s = 0.0    # time inside callbacks, and inside the model call
        self.model_s = 0.0
        self.io_s = 0.0      # callbacks that ran no frame (camera_info, pose) and diagnostics messages, as the
        # vehicle node's io_s: bench/bench_nodes.py adds the difference between two frames to the frame's callback
        self.pub = self.create_publisher(CompressedImage, TOPICS["feature"], FEATURE_PUB)
        self.diag = self.create_publisher(DiagnosticArray, TOPICS["diagnostics"], DIAGNOSTICS)
        sensor = SENSOR_QOS[p["sensor_qos"]]
        subs = [("info", CameraInfo, self.on_info), ("pose", PoseStamped, self.on_pose),
                ("image", CompressedImage, self.on_image)]
        if self.boxes:
            subs.append(("vehicle_pose", PoseStamped, self.on_vehicle_pose))
        for key, cls, cb in subs:
            self.create_subscription(cls, TOPICS[key], lambda msg, cb=cb: self._timed(cb, msg), sensor)
        if self.boxes:   # runs only while an image waits for its vehicle pose
            self.hold_timer = self.create_timer(HOLD_TICK_S, lambda: self._timed(lambda _m, t0: self.run_held(t0), None))
            self.hold_timer.cancel()
        watch(self, PARAMS, self.apply_param)
        self.add_on_set_parameters_callback(self.refuse_wire_mode_change)   # runs before watch's (newest first)
        self.get_logger().info(f"ready: preset {self.cfg.preset} variant {self.cfg.variant} wire {BOXES_FORMAT if self.boxes else self.wire.format} "
                               f"({'signed' if self.signer else 'unsigned'}) on {p['device']} (fast {p['fast']}, bf16 {p['bf16']}, {self.threads} threads), "
                               f"sensor_qos {p['sensor_qos']}; "
                               f"{self.resolve_topic_name(TOPICS['image'])} -> {self.resolve_topic_name(TOPICS['feature'])}")

    def refuse_wire_mode_change(self, params):
        from rcl_interfaces.msg import SetParametersResult
        for q in params:
            if q.name == "wire" and (q.value == BOXES) != self.boxes:
                return SetParametersResult(successful=False, reason=(
                    "wire boxes and a feature wire need different checkpoints (inf_only boxes vs a feature); "
                    "restart the node with -p wire:=..."))
        return SetParametersResult(successful=True)

    def apply_param(self, name: str, value) -> None:
        """wire / zstd: the next frame is encoded the new way (every feature message says how it is encoded)."""
        self.wire_params[name] = value
        if not self.boxes:
            self.wire = core.parse_wire(self.wire_params["wire"], self.wire_params["zstd"])

    def _timed(self, cb, msg) -> None:
        t0 = time.perf_counter()
        try:
            ran = cb(msg, t0)
        except Exception as e:  # noqa: BLE001 - any failure on one input costs that input, never the process
            self.frames_failed += 1
            what = "hold timer" if msg is None else f"{type(msg).__name__} at stamp {stamp_to_ns(msg.header.stamp)}"
            self.errors("input", f"{what} dropped "
                                 f"({self.frames_failed} failed so far): {type(e).__name__}: {e}")
            ran = False
        if not ran:
            self.io_s += time.perf_counter() - t0
        self.busy_s += time.perf_counter() - t0

    def on_info(self, msg: CameraInfo, _t0: float) -> bool:
        K, _, w, h = camera_info_arrays(msg)
        self.info = (K, (w, h), camera_info_r(msg))
        return self.run_held(_t0)

    def on_pose(self, msg: PoseStamped, _t0: float) -> bool:
        self.T_world_cam = pose_to_T(msg)
        return self.run_held(_t0)

    def on_vehicle_pose(self, msg: PoseStamped, _t0: float) -> bool:
        self.vehicle_poses.append((stamp_to_ns(msg.header.stamp), pose_to_T(msg)))
        return self.run_held(_t0)

    def run_held(self, t0: float) -> bool:
        """The held image, once camera_info and pose are in (and, with wire boxes, its vehicle pose is decided)."""
        if self.held is None or self.info is None or self.T_world_cam is None:
            return False
        msg, self.held = self.held, None
        return self.on_image(msg, t0, self.held_since)

    def hold(self, msg: CompressedImage, why: str, since: int | None = None) -> None:
        """Keep the newest image that cannot run yet; an older held one is skipped with one line."""
        if self.held is not None and self.held is not msg:
            self.skipped += 1
            self.get_logger().warning(f"image at stamp {stamp_to_ns(self.held.header.stamp)} skipped: {why} "
                                      f"({self.skipped} skipped so far)")
        self.held, self.held_since = msg, time.monotonic_ns() if since is None else since

    def on_image(self, msg: CompressedImage, t0: float, since: int | None = None) -> bool:
        stamp = stamp_to_ns(msg.header.stamp)
        if self.info is None or self.T_world_cam is None:
            missing = " and ".join(n for n, v in (("camera_info", self.info), ("camera pose", self.T_world_cam))
                                   if v is None)
            self.hold(msg, f"no {missing} received yet", since)
            return False
        if self.boxes:
            pose = self.vehicle_pose_for(msg, stamp, since)
            if pose is None:
                return False
            fmt, run = BOXES_FORMAT, lambda inp: boxes.run_boxes(self.det, inp, *pose, self.seq)
        else:
            fmt, run = self.wire.format, lambda inp: core.run_infra(self.cfg, self.model, inp, self.seq, self.wire)
        try:
            T_world_cam = join_camera(self.T_world_cam, self.info[2])   # exact affine camera: pose + CameraInfo r
            out = run(core.InfraInput(bytes(msg.data), self.info[0], self.info[1], T_world_cam, stamp))
        except (CodecError, ValueError) as e:  # a bad image: skip the frame, stay up
            self.frames_failed += 1
            self.errors("frame", f"frame at stamp {stamp} skipped ({self.frames_failed} failed so far): "
                                 f"{type(e).__name__}: {e}")
            return True
        self.publish(out.frame, fmt, stamp, out.payload_bytes, out.model_ms, out.timings_ms, t0)
        return True

    def vehicle_pose_for(self, msg: CompressedImage, stamp: int, since: int | None):
        """wire boxes: (pose stamp, T_world<-vehicle_lidar) nearest the image stamp once decided
        (boxes.choose_pose), else None: the image is held (its wait timed) or skipped with one line."""
        since = time.monotonic_ns() if since is None else since
        d = boxes.choose_pose(self.vehicle_poses, stamp, time.monotonic_ns() - since, self.pose_wait_ns,
                              self.max_pose_age_ns)
        if d.action == "wait":
            self.hold(msg, "a newer image came while it waited for its vehicle pose", since)
            if self.hold_timer.is_canceled():
                self.hold_timer.reset()
            return None
        if self.held is None and not self.hold_timer.is_canceled():
            self.hold_timer.cancel()
        if d.action == "skip":
            self.skipped += 1
            self.get_logger().warning(f"image at stamp {stamp} skipped: {d.reason} ({self.skipped} skipped so far)")
            return None
        return d.pose

    def publish(self, frame: bytes, fmt: str, stamp: int, payload_bytes: int, model_ms: float,
                timings_ms: dict, t0: float) -> None:
        """Sign (if asked), publish on the feature topic, and the frame's diagnostics."""
        data = frame
        if self.signer is not None:
            data, fmt = self.signer.sign(data, fmt)
        self.pub.publish(frame_to_msg(data, stamp, self.frame_id, fmt))
        self.seq += 1
        self.model_s += model_ms / 1e3
        status = InfraFrameStatus(stamp, dict(timings_ms), payload_bytes, len(data), len(data) - len(frame),
                                  self.frames_failed, self.seq - 1, self.skipped, 1e3 * (time.perf_counter() - t0),
                                  self.busy_s, self.model_s, self.io_s)
        t_diag = time.perf_counter()
        self.diag.publish(status.to_msg(self.frame_id))
        self.io_s += time.perf_counter() - t_diag   # this diagnostics message: in the next frame's io_s
