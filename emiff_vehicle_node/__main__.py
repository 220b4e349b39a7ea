"""`python -m emiff_vehicle_node --ros-args -p checkpoint:=... -p preset:=... -p max_age_ms:=200 -p wait_ms:=300`."""
from __future__ import annotations

import sys


def main(args: list[str] | None = None) -> int:
    """ros2/examples style: init (after the SHM profile), spin, tear down in finally; SIGINT/SIGTERM -> 0.

    Two executor threads: the model runs in its own callback group while subscriptions keep being served."""
    from msg_codec.ros_env import use_shm_profile
    use_shm_profile()  # before rclpy.init: Fast DDS reads it when the participant is made (spec/ros2_from_pypi.md §3)
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

    from emiff_vehicle_node.core import SetupError
    from emiff_vehicle_node.node import VehicleNode
    rclpy.init(args=sys.argv if args is None else args)
    node = None
    try:
        node = VehicleNode()
        rclpy.spin(node, executor=MultiThreadedExecutor(num_threads=2))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except SetupError as e:
        print(f"emiff_vehicle_node: {e}", file=sys.stderr)
        return 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
