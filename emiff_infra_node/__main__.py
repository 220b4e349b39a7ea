"""`python -m emiff_infra_node --ros-args -p checkpoint:=... -p preset:=... -p device:=cpu -p wire:=fp32`."""
from __future__ import annotations

import sys


def main(args: list[str] | None = None) -> int:
    """ros2/examples style: init (after the SHM profile), spin, tear down in finally; SIGINT/SIGTERM -> 0."""
    from msg_codec.ros_env import use_shm_profile
    use_shm_profile()  # before rclpy.init: Fast DDS reads it when the participant is made (spec/ros2_from_pypi.md §3)
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from emiff_infra_node.core import SetupError
    from emiff_infra_node.node import InfraNode
    rclpy.init(args=sys.argv if args is None else args)
    node = None
    try:
        node = InfraNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except SetupError as e:
        print(f"emiff_infra_node: {e}", file=sys.stderr)
        return 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
