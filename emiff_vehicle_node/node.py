"""emiff_vehicle_node: vehicle camera + localization and the infrastructure feature -> detections.

A thin rclpy shell around assemble.py (image + latest camera_info + vehicle pose looked up at the image
stamp + static camera mounting), pairing.py (which feature goes with which frame) and core.py (the model).
The executor (one thread) serves the subscriptions and the pairing timer, so features keep arriving and
wait_ms deadlines are kept while a frame runs; all torch work (loading, warm-up, every frame) runs on one
ModelThread (emiff_core/model_thread.py: a model run from another thread than the one that loaded it was
1.6x slower, docs/realtime.md). Frames leave the pairing in order and the model thread runs them in that
order: one detections message per frame. While a frame waits for its feature (or a feature for its frame),
the model thread computes what needs only the one that arrived (`ahead`: the image's f_veh, the feature's
infra scales), in its idle time, so the frame's own run is shorter; the numbers are the same.
A bad feature costs one error line and is dropped; its frame then runs vehicle-only. Any failure while handling
one input or one frame costs that frame (error lines rate-limited, with a count); a frame that fails (bad image,
insane pose, a model exception) still gets its detections message (no boxes) with an ERROR status in
/diagnostics (frames_failed), never a vehicle-only one. More than JOBS_MAX frames waiting for the model: the new
one is dropped and counted (frames_dropped, docs/reliability.md).

Topic names are relative (docs/nodes.md): `-r __ns:=/car3` moves them all, `-r name:=other` remaps one.
Parameters: the PARAMS table (ros_runtime/params.py checks them; runtime changes where marked).
"""
from __future__ import annotations

import time
from collections import OrderedDict

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import CameraInfo, CompressedImage
from visualization_msgs.msg import MarkerArray

from emiff_core.device import torch_threads
from emiff_core.model.detections import Detections
from emiff_core.model_thread import ModelThread
from emiff_vehicle_node import core
from emiff_vehicle_node.assemble import FrameAssembler
from emiff_vehicle_node.pairing import Pairing
from msg_codec import topics
from msg_codec.camera import camera_info_arrays, camera_info_r, join_camera, pose_to_T, stamp_to_ns
from msg_codec.diagnostics import VEHICLE_NODE, VehicleFrameStatus
from msg_codec.feature_frame import msg_to_frame_bytes
from msg_codec.markers import boxes_to_marker_array
from ros_runtime.params import Param, ParamError, above, at_least, declare, watch
from ros_runtime.qos import DETECTIONS, DIAGNOSTICS, FEATURE, SENSOR_QOS, SENSOR_QOS_PARAM
from ros_runtime.rate_log import RateLimitedLog

NAME = VEHICLE_NODE
# Pairing and pose deadlines: checked every DEADLINE_S while a frame waits, and not at all while none does
# (a 100 Hz wake-up of the executor during a frame took CPU and the GIL from the model thread on 2 cores).
DEADLINE_S = 0.01
HEALTH_S = 0.5      # the model thread's health check (a stopped thread ends the process)
INPUT_DEPTH = 100   # samples each camera / pose subscription holds (10 s of frames at 10 Hz)
AHEAD_IMAGES, AHEAD_FEATURES = 16, 4   # stages computed ahead that are kept (the oldest go first)
JOBS_MAX = 8   # frames queued for the model thread; beyond, a frame is dropped (counted): bounded memory and latency
TOPICS = {k: topics.relative(v) for k, v in {
    "image": topics.VEHICLE_IMAGE, "info": topics.VEHICLE_INFO, "cam_pose": topics.VEHICLE_CAM_POSE,
    "pose": topics.VEHICLE_POSE, "feature": topics.FEATURE, "detections": topics.DETECTIONS,
    "diagnostics": topics.DIAGNOSTICS}.items()}
PARAMS = (
    Param("checkpoint", "", "checkpoint file; '' = the shipped lite checkpoint"),
    Param("preset", "", "'' = the checkpoint's; otherwise must equal it"),
    Param("device", "cpu", "torch device: cpu, cuda, cuda:1"),
    Param("fast", True, "the exact fast path (BN folding, channels_last, jit; equal to eager within 1e-4)"),
    Param("bf16", False, "conv-heavy modules in bf16: faster, NOT exact (docs/realtime.md); needs fast"),
    Param("threads", 0, "torch threads of the model thread, 0 = every core this process may use", at_least(0)),
    Param("ahead", False, "compute a frame's image stage and a feature's scales as soon as each arrives, while "
          "the frame waits for its partner (the same numbers); for a node on its own cores: sharing 2 cores "
          "with the infrastructure node it competes with it (docs/realtime.md)"),
    Param("max_age_ms", 200.0, "a feature serves a frame when |stamp difference| <= this", at_least(0.0), True),
    Param("wait_ms", 300.0, "how long a frame waits for a feature no earlier frame used", at_least(0.0), True),
    Param("max_pose_gap_ms", 250.0, "vehicle poses around an image stamp may be this far apart", above(0.0), True),
    Param("pose_wait_ms", 200.0, "how long an image waits for a vehicle pose at or after its stamp", at_least(0.0), True),
    Param("pose_buffer", 400, "vehicle poses kept (400 = 4 s at 100 Hz)", at_least(2)),
    SENSOR_QOS_PARAM,
    Param("frame_id", "vehicle_lidar", "frame of the detections (the vehicle LiDAR frame)"),
    Param("trusted_keys", "", "'' = accept unsigned features; else comma-separated public key files: only "
          "features signed by one of them (docs/reliability.md)"),
    Param("replay_window_ms", 2000.0, "with trusted_keys: a feature this much older than the newest of its key "
          "is refused, as is a stamp seen before", above(0.0)),
)


def _bound(d: OrderedDict, n: int) -> None:
    while len(d) > n:
        d.popitem(last=False)


class VehicleNode(Node):
    def __init__(self):
        super().__init__(NAME)
        try:
            p = declare(self, PARAMS)
        except ParamError as e:
            raise core.SetupError(str(e)) from None
        self.frame_id = p["frame_id"]
        self.threads = torch_threads(p["threads"])
        self.ahead = p["ahead"]
        # stages computed ahead, on the model thread only: vehicle frame stamp -> VehicleImage,
        # feature stamp -> (infra scales, ms); bounded (a frame dropped later leaves its entry to age out)
        self.ahead_images: OrderedDict = OrderedDict()
        self.ahead_scales: OrderedDict = OrderedDict()
        self.last_run_stamp = -1
        load = lambda: core.load_model(p["checkpoint"], p["preset"], p["device"], fast=p["fast"],  # noqa: E731
                                       warm=True, bf16=p["bf16"])
        self.worker = ModelThread(load, name="vehicle-model", threads=self.threads)
        self.cfg = self.worker.model[0]
        self.frames = FrameAssembler(p["pose_buffer"], p["max_pose_gap_ms"], p["pose_wait_ms"])
        self.camera_r = None   # CameraInfo r of the vehicle camera; set with K, so every frame has it
        self.pairing = Pairing(p["max_age_ms"], p["wait_ms"])
        self.verifier = core.load_verifier(p["trusted_keys"], p["replay_window_ms"])
        self.errors = RateLimitedLog(self.get_logger().error)     # 10 lines at once, then one per second
        self.warnings = RateLimitedLog(self.get_logger().warning)
        self.counts = {"frames_fused": 0, "frames_vehicle_only": 0, "bad_features": 0, "frames_skipped": 0,
                       "frames_failed": 0, "bad_inputs": 0, "frames_dropped_overload": 0, "frames_lost_dds": 0}
        self.io_s = self.compute_s = self.model_s = 0.0   # seconds in io / compute callbacks, in the model call
        self.det_pub = self.create_publisher(MarkerArray, TOPICS["detections"], DETECTIONS)
        self.diag = self.create_publisher(DiagnosticArray, TOPICS["diagnostics"], DIAGNOSTICS)
        self.deadline = self.create_timer(DEADLINE_S, self.tick)
        self.deadline.cancel()                 # started by release() when a frame waits
        self.create_timer(HEALTH_S, self.worker.check)
        self.create_subscription(CompressedImage, TOPICS["feature"], self.on_feature, FEATURE)
        base = SENSOR_QOS[p["sensor_qos"]]   # a burst is held in the readers, not overwritten there (INPUT_DEPTH)
        sensor = QoSProfile(history=base.history, depth=INPUT_DEPTH, reliability=base.reliability,
                            durability=base.durability)
        for key, cls, cb in (("pose", PoseStamped, self.on_pose), ("cam_pose", PoseStamped, self.on_camera_pose),
                             ("info", CameraInfo, self.on_info), ("image", CompressedImage, self.on_image)):
            events = SubscriptionEventCallbacks(message_lost=lambda info, key=key: self.on_lost(key, info))
            self.create_subscription(cls, TOPICS[key], lambda msg, cb=cb: self._timed(cb, msg), sensor,
                                     event_callbacks=events)
        watch(self, PARAMS, self.apply_param)
        self.get_logger().info(
            f"ready: preset {self.cfg.preset} variant {self.cfg.variant} on {p['device']} (fast {p['fast']}, "
            f"bf16 {p['bf16']}, {self.threads} threads), max_age_ms "
            f"{p['max_age_ms']} wait_ms {p['wait_ms']} max_pose_gap_ms {p['max_pose_gap_ms']}, sensor_qos "
            f"{p['sensor_qos']}; {self.resolve_topic_name(TOPICS['image'])} -> "
            f"{self.resolve_topic_name(TOPICS['detections'])}")

    def apply_param(self, name: str, value) -> None:
        """Runtime changes of the parameters marked runtime in PARAMS (each a plain attribute store)."""
        if name == "max_age_ms":
            self.pairing.max_age_ns = int(value * 1e6)
        elif name == "wait_ms":
            self.pairing.wait_ns = int(value * 1e6)
        elif name == "max_pose_gap_ms":
            self.frames.set_max_pose_gap_ms(value)
        elif name == "pose_wait_ms":
            self.frames.set_pose_wait_ms(value)

    def _timed(self, cb, msg) -> None:
        t0 = time.perf_counter()
        try:
            cb(msg)
            self.assemble()
            self.arm()
        except Exception as e:  # noqa: BLE001 - any failure on one input costs that input, never the process
            self.counts["bad_inputs"] += 1
            self.errors("input", f"{type(msg).__name__} at stamp {stamp_to_ns(msg.header.stamp)} dropped "
                                 f"({self.counts['bad_inputs']} so far): {type(e).__name__}: {e}")
        self.io_s += time.perf_counter() - t0

    def on_lost(self, key: str, info) -> None:
        """Messages of one input topic the middleware reports lost before delivery (images: frames_lost_dds)."""
        if key == "image":
            self.counts["frames_lost_dds"] += int(info.total_count_change)
        self.warnings("lost", f"{info.total_count_change} message(s) on input {key} lost before delivery")

    def on_pose(self, msg: PoseStamped) -> None:
        self.frames.add_pose(stamp_to_ns(msg.header.stamp), pose_to_T(msg))

    def on_camera_pose(self, msg: PoseStamped) -> None:
        self.frames.add_camera_pose(stamp_to_ns(msg.header.stamp), pose_to_T(msg))

    def on_info(self, msg: CameraInfo) -> None:
        self.camera_r = camera_info_r(msg)   # the non-rigid residual S of the camera (identity when rigid)
        self.frames.set_info(camera_info_arrays(msg)[0])

    def on_image(self, msg: CompressedImage) -> None:
        self.frames.add_image(stamp_to_ns(msg.header.stamp), bytes(msg.data), time.monotonic_ns())

    def assemble(self) -> None:
        """Frames whose pose is known go to the pairing; frames that cannot be completed are logged once."""
        if not self.frames.waiting():
            return
        done, skipped = self.frames.ready(time.monotonic_ns())
        for s in skipped:
            self.counts["frames_skipped"] += 1
            self.warnings("skipped", f"vehicle frame at stamp {s.stamp_ns} skipped: {s.reason} "
                                      f"({self.counts['frames_skipped']} skipped so far)")
        for frame in done:
            self.pairing.add_frame(frame, frame.stamp_ns, time.monotonic_ns())
            if self.ahead:
                self.worker.submit_ahead(self.image_ahead, frame)
        if done:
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
        if self.ahead and self.cfg.use_infra:
            self.worker.submit_ahead(self.feature_ahead, feature)
        self.release()
        self.io_s += time.perf_counter() - t0

    def tick(self) -> None:
        self.release()

    def release(self) -> None:
        """Hand decided frames to the model thread, in order (executor thread: inputs and the timer)."""
        self.assemble()
        if self.pairing.waiting():
            for job in self.pairing.ready(time.monotonic_ns()):
                if self.worker.pending() >= JOBS_MAX:
                    self.counts["frames_dropped_overload"] += 1
                    self.warnings("overload", f"vehicle frame at stamp {job.stamp_ns} dropped: {JOBS_MAX} frames "
                                              f"wait for the model ({self.counts['frames_dropped_overload']} so far)")
                    continue
                self.worker.submit(self.run, job)
        self.arm()

    def arm(self) -> None:
        """The deadline timer runs exactly while a frame waits for its pose or its feature."""
        waiting = bool(self.pairing.waiting() or self.frames.waiting())
        if waiting and self.deadline.is_canceled():
            self.deadline.reset()
        elif not waiting and not self.deadline.is_canceled():
            self.deadline.cancel()

    def destroy_node(self) -> None:
        self.worker.close()      # finish the frame in flight before the publishers go
        super().destroy_node()

    def image_ahead(self, loaded, frame) -> None:
        """Model thread, while the frame waits for its feature: decode, prepare and f_veh of its image."""
        if frame.stamp_ns <= self.last_run_stamp or frame.stamp_ns in self.ahead_images:
            return               # the frame has run already (or this is a repeat)
        try:
            self.ahead_images[frame.stamp_ns] = core.prepare_vehicle_image(self.cfg, loaded[1], frame.jpeg, True)
        except Exception:  # noqa: BLE001 - the frame itself runs into the same error and reports it
            return
        _bound(self.ahead_images, AHEAD_IMAGES)

    def feature_ahead(self, loaded, feature) -> None:
        """Model thread, as soon as a feature is checked: its infra scales (decoder, multi-scale block, MFC)."""
        if feature.stamp_ns in self.ahead_scales:
            return
        try:
            self.ahead_scales[feature.stamp_ns] = core.infra_scales(self.cfg, loaded[1], feature)
        except Exception:  # noqa: BLE001 - a frame using this feature runs into the same error and reports it
            return
        _bound(self.ahead_scales, AHEAD_FEATURES)

    def run(self, loaded, job) -> None:
        """One frame on the model thread: run_vehicle, detections, diagnostics."""
        t0 = time.perf_counter()
        f, feature = job.frame, job.feature
        self.last_run_stamp = max(self.last_run_stamp, f.stamp_ns)
        image = self.ahead_images.pop(f.stamp_ns, None)
        scales = self.ahead_scales.get(feature.stamp_ns) if feature is not None else None
        try:
            T_world_cam = join_camera(f.T_world_camera, self.camera_r)   # exact affine camera: pose + CameraInfo r
            inp = core.VehicleInput(f.jpeg, f.K, T_world_cam, f.T_world_vehicle_lidar, f.stamp_ns)
            out = core.run_vehicle(self.cfg, loaded[1], inp, feature, image, scales)
            dets, timings = out.detections, dict(out.timings_ms)
            failed = None
        except Exception as e:  # noqa: BLE001 - bad input or a model crash: this frame fails, the node stays up
            failed = f"{type(e).__name__}: {e}"
            self.errors("frame", f"vehicle frame at stamp {f.stamp_ns} failed "
                                 f"({self.counts['frames_failed'] + 1} so far): {failed}")
            dets, timings, feature = Detections.empty(), {}, None
        self.det_pub.publish(boxes_to_marker_array(dets.boxes, dets.scores, f.stamp_ns, self.frame_id, ns="car"))
        fused = feature is not None
        self.compute_s += time.perf_counter() - t0
        self.counts["frames_failed" if failed else "frames_fused" if fused else "frames_vehicle_only"] += 1
        self.model_s += timings.get("model_ms", 0.0) / 1e3
        status = VehicleFrameStatus(
            f.stamp_ns, timings, fused, job.reason, job.waited_ns / 1e6, len(dets), f.pose_status, f.pose_gap_ns / 1e6,
            feature_stamp_ns=feature.stamp_ns if fused else -1,
            feature_age_ms=(f.stamp_ns - feature.stamp_ns) / 1e6 if fused else -1.0,
            feature_payload_bytes=feature.payload_bytes if fused else 0,
            feature_frame_bytes=feature.frame_bytes if fused else 0,
            frames_dropped=(self.counts["frames_skipped"] + self.counts["frames_dropped_overload"]
                            + self.counts["frames_lost_dds"]), queue_jobs=self.worker.pending(),
            frame_ms=1e3 * (time.perf_counter() - t0), io_s=self.io_s, compute_s=self.compute_s,
            model_s=self.model_s, counts=dict(self.counts), error=failed or "")
        t_diag = time.perf_counter()
        self.diag.publish(status.to_msg(self.frame_id))
        self.io_s += time.perf_counter() - t_diag   # this diagnostics message: in the next frame's io_s
