"""`python -m emiff_infra_node --ros-args -p checkpoint:=... -p preset:=... -p device:=cpu -p wire:=fp32`."""
from __future__ import annotations

import sys


def main(args: list[str] | None = None) -> int:
    """Init (after the SHM profile), spin one thread, tear down; SIGINT/SIGTERM -> 0, a bad parameter -> 2."""
    from ros_runtime.ros_env import run_node

    def make_node():
        from emiff_infra_node.node import InfraNode  # the ROS node class, imported after rclpy.init
        return InfraNode()
    from emiff_infra_node.core import SetupError
    return run_node("emiff_infra_node", make_node, SetupError, args)


if __name__ == "__main__":
    sys.exit(main())
