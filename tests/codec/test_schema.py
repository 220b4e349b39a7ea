"""ros2msg schema text: structure, and an independent decoder (mcap_ros2) built from it reads rclpy's CDR."""
from __future__ import annotations

import array
import io
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock

from msg_codec.camera import camera_info_msg, ns_to_stamp, pose_msg
from msg_codec.diagnostics import Level, diagnostic_array
from msg_codec.errors import SchemaError
from msg_codec.feature_frame import FeatureFrame, encode_frame, frame_format, frame_to_msg
from msg_codec.markers import boxes_to_marker_array
from msg_codec.schema import SEPARATOR, dependencies, schema_text

STAMP = 1626155123456789012


def sample_messages() -> dict[str, object]:
    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, 3] = [441234.123456789, 4427431.987654321, 37.1]
    frame = FeatureFrame(np.abs(rng.normal(size=(1, 1, 68, 120))).astype(np.float32), np.eye(3), (1920, 1080),
                         (0.5, 0.5), (544, 960), T, STAMP, 3)
    boxes = np.column_stack([rng.uniform(0, 50, (3, 3)), rng.uniform(1, 5, (3, 3)), rng.uniform(-3, 3, 3)])
    return {
        "sensor_msgs/msg/CompressedImage": frame_to_msg(encode_frame(frame, "int8", None, True), STAMP,
                                                        "infrastructure_camera", frame_format("int8", None, True)),
        "sensor_msgs/msg/CameraInfo": camera_info_msg(np.array([[2000.0, 0, 960], [0, 2000, 540], [0, 0, 1]]),
                                                      [-0.4, 0.5, -0.001, 0.0003, 0], 1920, 1080, STAMP, "cam"),
        "geometry_msgs/msg/PoseStamped": pose_msg(T, STAMP),
        "visualization_msgs/msg/MarkerArray": boxes_to_marker_array(boxes, rng.uniform(size=3), STAMP, labels=True),
        "diagnostic_msgs/msg/DiagnosticArray": diagnostic_array(STAMP, "emiff_vehicle_node", Level.WARN, "stale",
                                                                {"bytes": 32924, "age_ms": 101.5}),
        "rosgraph_msgs/msg/Clock": Clock(clock=ns_to_stamp(STAMP)),
    }


def same(ros, dec, path="msg") -> None:
    """Field-by-field equality of an rclpy message and an mcap_ros2 decoded one."""
    if hasattr(ros, "get_fields_and_field_types"):
        for name in ros.get_fields_and_field_types():
            same(getattr(ros, name), getattr(dec, name), f"{path}.{name}")
    elif isinstance(ros, (bytes, array.array)) and isinstance(dec, (bytes, bytearray)):
        assert bytes(ros) == bytes(dec), path
    elif isinstance(ros, bytes) and isinstance(dec, int):       # a `byte` field
        assert ros == bytes([dec]), path
    elif isinstance(ros, (list, tuple, array.array, np.ndarray)):
        assert len(ros) == len(dec), path
        for i, (a, b) in enumerate(zip(ros, dec)):
            same(a, b, f"{path}[{i}]")
    else:
        assert ros == dec, f"{path}: {ros!r} != {dec!r}"


def test_mcap_ros2_decodes_rclpy_cdr_with_our_schemas():
    msgs = sample_messages()
    buf = io.BytesIO()
    w = Writer(buf)
    w.start(profile="ros2", library="test_schema")
    for i, (name, msg) in enumerate(msgs.items()):
        sid = w.register_schema(name=name, encoding="ros2msg", data=schema_text(name).encode())
        cid = w.register_channel(topic=f"/t{i}", message_encoding="cdr", schema_id=sid)
        w.add_message(channel_id=cid, log_time=STAMP, publish_time=STAMP, data=serialize_message(msg))
    w.finish()
    buf.seek(0)
    reader = make_reader(buf, validate_crcs=True, decoder_factories=[DecoderFactory()])
    seen = set()
    for schema, _channel, message, decoded in reader.iter_decoded_messages():
        assert message.log_time == STAMP
        # reference: rclpy's own reading of the same bytes (float32 fields are rounded on the wire)
        same(deserialize_message(message.data, type(msgs[schema.name])), decoded, schema.name)
        seen.add(schema.name)
        if schema.name.endswith("CompressedImage"):                   # the feature frame, byte for byte
            assert bytes(decoded.data) == bytes(msgs[schema.name].data) and decoded.format.startswith("emiff")
        if schema.name.endswith("MarkerArray"):
            assert len(decoded.markers) == 7 and decoded.markers[1].text == msgs[schema.name].markers[1].text
    assert seen == set(msgs)


def test_structure_compressed_image():
    text = schema_text()                                            # default: sensor_msgs/msg/CompressedImage
    root = (Path(sys.prefix) / "share/sensor_msgs/msg/CompressedImage.msg").read_text()
    assert text.startswith(root.rstrip("\n"))
    names = re.findall(r"^MSG: (\S+)$", text, flags=re.M)
    assert names == ["std_msgs/Header", "builtin_interfaces/Time"]
    assert text.count(SEPARATOR + "\nMSG: ") == 2


def test_marker_array_dependencies_once_each():
    names = re.findall(r"^MSG: (\S+)$", schema_text("visualization_msgs/msg/MarkerArray"), flags=re.M)
    assert len(names) == len(set(names)) == 12                      # docs/architecture.md#mcap
    for dep in ("visualization_msgs/Marker", "sensor_msgs/CompressedImage", "visualization_msgs/UVCoordinate",
                "visualization_msgs/MeshFile", "std_msgs/Header", "builtin_interfaces/Duration"):
        assert dep in names


def test_dependencies_grammar():
    text = """# comment only
int32 A=3             # a constant
string<=10 S="x"
string NAME="a # not a comment start"
float64[9] k
uint8[] data
geometry_msgs/Point[<=4] pts
Header header
pkg_b/msg/Thing thing 
Local local  # same package
Local[] again
"""
    assert dependencies("pkg_a", text) == [("geometry_msgs", "Point"), ("std_msgs", "Header"),
                                           ("pkg_b", "Thing"), ("pkg_a", "Local")]
    with pytest.raises(SchemaError, match="line 1"):
        dependencies("pkg_a", "lonely_token")
    with pytest.raises(SchemaError, match="neither builtin"):
        dependencies("pkg_a", "weird-type x")


def test_unknown_or_malicious_names():
    with pytest.raises(SchemaError, match="no sensor_msgs/msg/NoSuch.msg"):
        schema_text("sensor_msgs/msg/NoSuch")
    for bad in ("../../etc/passwd", "sensor_msgs/msg/../Image", "CompressedImage", "Sensor/msg/X"):
        with pytest.raises(SchemaError, match="expected 'pkg/msg/Type'"):
            schema_text(bad)
    assert schema_text("sensor_msgs/CompressedImage") == schema_text("sensor_msgs/msg/CompressedImage")
