"""The wire: feature frame codec and ROS message <-> array conversions. numpy and ROS message types only, never torch.

  feature_frame  FeatureFrame, encode_frame / decode_frame (untrusted bytes, Limits), frame_format,
                 frame_to_msg / msg_to_frame_bytes (the sensor_msgs/CompressedImage carrier)
  quantize       fp16 / int8 maths with stated error bounds (torch twin: emiff_core/model/wire_sim.py)
  markers        boxes (N, 7) + scores <-> visualization_msgs/MarkerArray
  camera         CameraInfo, PoseStamped, builtin_interfaces/Time <-> numpy / integer ns
  diagnostics    diagnostic_msgs/DiagnosticArray for the nodes
  schema         ros2msg schema text for MCAP channels
  qos            the project's QoS profiles and rosbag2's offered_qos_profiles text
  pose_buffer    bounded stamp-ordered poses, lookup with interpolation
  tf             tf2_msgs/TFMessage CDR for recordings (tf2_msgs is not on PyPI)
  params         node parameter tables: declare, check, runtime changes
  errors         CodecError and its subclasses

The ROS-message modules are imported lazily (PEP 562), so decoding a frame needs numpy and zstandard only.
"""
from __future__ import annotations

import importlib

from msg_codec.errors import *  # noqa: F401,F403  (the exception tree is part of the API)
from msg_codec.errors import CodecError
from msg_codec.feature_frame import (FeatureFrame, Limits, decode_frame, encode_frame, frame_format,
                                     parse_frame_format)
from msg_codec.quantize import QuantMode, WireDtype

_LAZY = {
    "frame_to_msg": "msg_codec.feature_frame", "msg_to_frame_bytes": "msg_codec.feature_frame",
    "boxes_to_marker_array": "msg_codec.markers", "marker_array_to_boxes": "msg_codec.markers",
    "camera_info_msg": "msg_codec.camera", "camera_info_arrays": "msg_codec.camera",
    "pose_msg": "msg_codec.camera", "pose_to_T": "msg_codec.camera", "split_camera": "msg_codec.camera",
    "join_camera": "msg_codec.camera", "camera_T_world": "msg_codec.camera",
    "stamp_to_ns": "msg_codec.camera", "ns_to_stamp": "msg_codec.camera",
    "diagnostic_array": "msg_codec.diagnostics", "diagnostic_values": "msg_codec.diagnostics",
    "schema_text": "msg_codec.schema",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'msg_codec' has no attribute {name!r}")


__all__ = ["CodecError", "FeatureFrame", "Limits", "decode_frame", "encode_frame", "frame_format",
           "parse_frame_format", "QuantMode", "WireDtype", *_LAZY]
