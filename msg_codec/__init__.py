"""The wire: feature frame codec and ROS message <-> array conversions. numpy and ROS message types only, never torch.

  feature_frame  FeatureFrame, encode_frame / decode_frame (untrusted bytes, Limits), frame_format,
                 frame_to_msg / msg_to_frame_bytes (the sensor_msgs/CompressedImage carrier)
  quantize       fp16 / int8 maths with stated error bounds (torch twin: emiff_core/model/wire_sim.py)
  markers        boxes (N, 7) + scores <-> visualization_msgs/MarkerArray
  camera         CameraInfo, PoseStamped, builtin_interfaces/Time <-> numpy / integer ns
  diagnostics    diagnostic_msgs/DiagnosticArray for the nodes
  schema         ros2msg schema text for MCAP channels
  topics         the project's default topic names
  signing        Ed25519 trailer on feature frames
  pose_buffer    bounded stamp-ordered poses, lookup with interpolation
  tf             tf2_msgs/TFMessage CDR for recordings (tf2_msgs is not on PyPI)
  errors         CodecError and its subclasses

Import from the modules (`from msg_codec.feature_frame import decode_frame`); decoding a frame needs numpy and
zstandard only.
"""
