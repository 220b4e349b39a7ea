"""Node parameters have one source, each node's PARAMS table: config/*.yaml lists exactly those names with those
defaults (same value and type), and each node's topic names are the project's (msg_codec/topics.py; the nodes
use them relative, so that a namespace moves them)."""
from pathlib import Path

import pytest
import yaml

from emiff_infra_node import node as infra_node
from emiff_vehicle_node import node as vehicle_node
from msg_codec import topics

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("module, yaml_file", [(infra_node, "config/infra_node.yaml"),
                                               (vehicle_node, "config/vehicle_node.yaml")])
def test_yaml_lists_every_parameter_with_its_default(module, yaml_file):
    doc = yaml.safe_load((REPO / yaml_file).read_text())
    assert list(doc) == ["/**"]
    params = doc["/**"]["ros__parameters"]
    defaults = {p.name: p.default for p in module.PARAMS}
    assert sorted(params) == sorted(defaults)                       # the same names, none missing or extra
    for k, v in defaults.items():
        assert params[k] == v and type(params[k]) is type(v), (yaml_file, k, params[k], v)


def test_node_topics_are_the_project_topic_names():
    """The nodes subscribe and publish relative names (they take a namespace), /diagnostics stays absolute;
    the names are the ones docs/nodes.md documents."""
    assert infra_node.TOPICS == {
        "image": "infrastructure/camera/image/compressed", "info": "infrastructure/camera/camera_info",
        "pose": "infrastructure/camera/pose", "feature": "infrastructure/emiff/feature",
        "vehicle_pose": "vehicle/pose", "diagnostics": "/diagnostics"}      # vehicle_pose: wire boxes only
    assert vehicle_node.TOPICS == {
        "image": "vehicle/camera/image/compressed", "info": "vehicle/camera/camera_info",
        "cam_pose": "vehicle/camera/pose", "pose": "vehicle/pose", "feature": "infrastructure/emiff/feature",
        "detections": "vehicle/emiff/detections", "diagnostics": "/diagnostics"}
    names = {v for k, v in vars(topics).items() if k.isupper() and isinstance(v, str) and v.startswith("/")}
    for module in (infra_node, vehicle_node):
        assert {"/" + n.lstrip("/") for n in module.TOPICS.values()} <= names, module.NAME
