"""Synthetic DAIR-V2X-C scenes: `generate` in dataset.py (the command `emiff sample OUT --pairs N --seed S`:
emiff_cli/sample_cmd.py).

scene.py (world, traffic via traffic.py, rigs, timing) -> render.py (+ ground.py) -> labels.py, pcd.py ->
layout.py (the released file layout and schemas, docs/architecture.md#the-dair-v2x-c-folder).
"""
from replay.synthetic.dataset import generate
from replay.synthetic.render import render_view
from replay.synthetic.scene import Scene, build_scene

__all__ = ["Scene", "build_scene", "generate", "render_view"]
