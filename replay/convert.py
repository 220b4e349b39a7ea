"""`emiff convert DAIR_ROOT OUT.mcap`: the replay topics of docs/architecture.md#topics-frames-and-stamps for every pair, in an MCAP
(docs/architecture.md#files: profile ros2, ros2msg schemas, cdr messages, log time = publish time = stamp, zstd chunks).

Each pair gives 8 messages: vehicle image/camera_info/camera pose/vehicle pose and GT at the vehicle
image_timestamp, infrastructure image/camera_info/camera pose at the infrastructure image_timestamp.
A camera whose released calibration is not rigid travels as pose = the rigid frame of its left polar
decomposition and CameraInfo r = the residual S (msg_codec/camera.py, docs/dataset.md).
A pair's messages are sorted by log time; pairs follow data_info order (docs/architecture.md#the-dair-v2x-c-folder), so a
replay gives the frames in the order the evaluation uses. Metadata `emiff.convert` keeps the arguments
and `emiff.pairs` the pair ids, so that a recording of the detections can be scored later.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from replay.pairs_meta import METADATA_PAIRS, PairRow, encode_pairs  # noqa: F401  (METADATA_PAIRS: re-exported)
from msg_codec.topics import (GT_BOXES, INFRA_CAM_POSE, INFRA_IMAGE, INFRA_INFO, VEHICLE_CAM_POSE, VEHICLE_IMAGE,
                              VEHICLE_INFO, VEHICLE_POSE)

# (topic, type) of every replay topic, in the order a pair writes them at equal stamps.
TOPIC_TYPES: dict[str, str] = {
    INFRA_IMAGE: "sensor_msgs/msg/CompressedImage",
    INFRA_INFO: "sensor_msgs/msg/CameraInfo",
    INFRA_CAM_POSE: "geometry_msgs/msg/PoseStamped",
    VEHICLE_IMAGE: "sensor_msgs/msg/CompressedImage",
    VEHICLE_INFO: "sensor_msgs/msg/CameraInfo",
    VEHICLE_CAM_POSE: "geometry_msgs/msg/PoseStamped",
    VEHICLE_POSE: "geometry_msgs/msg/PoseStamped",
    GT_BOXES: "visualization_msgs/msg/MarkerArray",
}
# Frames (docs/architecture.md#topics-frames-and-stamps).
VEHICLE_CAMERA_FRAME = "vehicle_camera"
INFRA_CAMERA_FRAME = "infrastructure_camera"
VEHICLE_LIDAR_FRAME = "vehicle_lidar"
WORLD_FRAME = "world"

TF_TYPE = "tf2_msgs/msg/TFMessage"       # /tf and /tf_static (msg_codec/tf.py)
METADATA_CONVERT = "emiff.convert"


def _image_msg(path: Path, stamp_ns: int, frame_id: str):
    from sensor_msgs.msg import CompressedImage
    from msg_codec.camera import ns_to_stamp
    msg = CompressedImage()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.format = "jpeg"
    msg.data = path.read_bytes()  # the dataset JPEG as it is (bytes assignment: ~1 ms for 6 MB, docs/architecture.md#large-messages-and-shared-memory)
    return msg


def pair_messages(pair) -> list[tuple[str, int, object]]:
    """One PairSample -> [(topic, stamp_ns, rclpy message)] sorted by stamp (stable: vehicle side first at ties).

    At one stamp the image comes last, after the poses and camera_info, as a camera driver and a
    localization source running ahead of it would deliver them: the nodes take the image as the trigger
    and use the latest camera_info and pose (docs/nodes.md)."""
    from msg_codec.camera import camera_info_msg, pose_msg, split_camera
    from msg_codec.markers import boxes_to_marker_array
    v_ns = int(pair.vehicle_stamp_us) * 1000
    i_ns = int(pair.infra_stamp_us) * 1000
    vc, ic = pair.vehicle_cam, pair.infra_cam
    # a camera calibrated as a non-rigid map travels as its rigid part (pose) and residual S (CameraInfo r)
    (T_world_vc, S_v), (T_world_ic, S_i) = split_camera(vc.T_world_cam), split_camera(ic.T_world_cam)
    boxes = np.asarray(pair.gt_boxes, dtype=np.float64).reshape(-1, 7)  # (N, 7) vehicle_lidar
    out = [
        (VEHICLE_POSE, v_ns, pose_msg(pair.T_world_vehicle_lidar, v_ns, WORLD_FRAME)),
        (VEHICLE_CAM_POSE, v_ns, pose_msg(T_world_vc, v_ns, WORLD_FRAME)),
        (VEHICLE_INFO, v_ns, camera_info_msg(vc.K, vc.D, vc.width, vc.height, v_ns, VEHICLE_CAMERA_FRAME, S_v)),
        (GT_BOXES, v_ns, boxes_to_marker_array(boxes, np.ones(len(boxes)), v_ns, VEHICLE_LIDAR_FRAME, ns="car")),
        (VEHICLE_IMAGE, v_ns, _image_msg(Path(pair.vehicle_image), v_ns, VEHICLE_CAMERA_FRAME)),
        (INFRA_CAM_POSE, i_ns, pose_msg(T_world_ic, i_ns, WORLD_FRAME)),
        (INFRA_INFO, i_ns, camera_info_msg(ic.K, ic.D, ic.width, ic.height, i_ns, INFRA_CAMERA_FRAME, S_i)),
        (INFRA_IMAGE, i_ns, _image_msg(Path(pair.infra_image), i_ns, INFRA_CAMERA_FRAME)),
    ]
    return sorted(out, key=lambda m: m[1])


def register_tf(writer):
    """/tf and /tf_static channels (with the QoS tf2 offers them with) and the pose -> TF tracker."""
    from ros_runtime.qos import TF, TF_STATIC, offered_qos_text
    from msg_codec.tf import TF_STATIC_TOPIC, TF_TOPIC, TfFromPoses
    writer.channel(TF_STATIC_TOPIC, TF_TYPE, offered_qos_text([TF_STATIC]))
    writer.channel(TF_TOPIC, TF_TYPE, offered_qos_text([TF]))
    return TfFromPoses()


def pairs_metadata(pairs) -> dict[str, str]:
    """The `emiff.pairs` record of these pairs (replay/pairs_meta.py)."""
    return encode_pairs([PairRow(int(p.vehicle_stamp_us) * 1000, p.vehicle_id, p.infra_id,
                                 int(p.infra_stamp_us) * 1000) for p in pairs])


def convert(root: str | Path, out: str | Path, split: str = "all", split_file: str | None = None,
            async_k: int = 0, limit: int | None = None, progress: bool = True):
    """Write OUT (atomically). Returns the McapWriter (closed) with its per-topic counts and bytes."""
    from rclpy.serialization import serialize_message
    from emiff_core.data import load_pairs
    from replay.mcap_io import McapWriter
    from replay.progress import Progress

    from emiff_core.data import DatasetError
    from replay.out_path import check_output
    check_output(out, inputs=[root], datasets=[root])
    pairs = load_pairs(root, split=split, split_file=split_file, async_k=async_k, limit=limit)
    if not pairs:    # an empty split, ids missing from the data, every pair dropped by --async-k
        raise DatasetError(Path(root) / "cooperative" / "data_info.json", f"split {split!r}",
                           f"at least one pair (async_k {async_k})", "none")
    args = {"root": str(Path(root).resolve()), "split": split, "split_file": str(split_file or ""),
            "async_k": str(async_k), "limit": "" if limit is None else str(limit)}
    with McapWriter(out, library="emiff convert") as writer:
        tf = register_tf(writer)
        with Progress(len(pairs), "convert", stream=sys.stderr if progress else _NullStream()) as bar:
            for index, pair in enumerate(pairs):
                for topic, stamp_ns, msg in pair_messages(pair):
                    # MCAP sequence = pair index: `emiff replay --limit` groups a pair's messages by it
                    writer.write(topic, TOPIC_TYPES[topic], serialize_message(msg), stamp_ns, stamp_ns, sequence=index)
                    for tf_topic, tf_stamp, data in tf.add(topic, msg):
                        writer.write(tf_topic, TF_TYPE, data, tf_stamp, tf_stamp, sequence=index)
                bar.update()
        writer.add_metadata(METADATA_CONVERT, args)
        writer.add_metadata(METADATA_PAIRS, pairs_metadata(pairs))
    return writer


class _NullStream:
    def write(self, _s: str) -> None:
        pass

    def flush(self) -> None:
        pass
