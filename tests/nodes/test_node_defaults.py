"""Node parameters have one source, each node's PARAMS: config/*.yaml lists exactly those names with those
defaults (same value and type), and the topic defaults are the names of msg_codec/topics.py."""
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
    assert list(doc) == [module.NAME]
    params = doc[module.NAME]["ros__parameters"]
    assert list(params) == list(module.PARAMS)                     # same names, same order
    for k, v in module.PARAMS.items():
        assert params[k] == v and type(params[k]) is type(v), (yaml_file, k, params[k], v)


def test_topic_defaults_are_the_project_topic_names():
    names = {v for k, v in vars(topics).items() if k.isupper() and isinstance(v, str) and v.startswith("/")}
    for module in (infra_node, vehicle_node):
        for k, v in module.PARAMS.items():
            if k.endswith("_topic"):
                assert v in names, (module.NAME, k, v)
    assert len(names) == len(set(names)) >= 12
