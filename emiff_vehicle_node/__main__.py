"""`python -m emiff_vehicle_node --ros-args -p checkpoint:=... -p preset:=... -p max_age_ms:=200 -p wait_ms:=300`."""
from __future__ import annotations

import sys


def main(args: list[str] | None = None) -> int:
    """Init (after the SHM profile), spin, tear down; SIGINT/SIGTERM -> 0, a bad parameter -> 2.

    One executor thread for the ROS side; the model has its own thread (node.py, emiff_core/model_thread.py)."""
    from ros_runtime.ros_env import run_node

    def make_node():
        from emiff_vehicle_node.node import VehicleNode  # the ROS node class, imported after rclpy.init
        return VehicleNode()
    from emiff_vehicle_node.core import SetupError
    return run_node("emiff_vehicle_node", make_node, SetupError, args)


if __name__ == "__main__":
    sys.exit(main())
