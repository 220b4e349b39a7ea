"""Environment every ROS process of the project runs with (no torch, no rclpy import here).

Fast DDS reads FASTRTPS_DEFAULT_PROFILES_FILE when a participant is created, so call
`use_shm_profile()` before `rclpy.init()`, and pass `ros_env(...)` to every child process.
"""
from __future__ import annotations

import os
from pathlib import Path

SHM_PROFILE = Path(__file__).with_name("fastdds_shm.xml")


def use_shm_profile() -> None:
    """Point Fast DDS at the shipped shared-memory profile unless the user chose another one."""
    os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(SHM_PROFILE))


def ros_env(domain_id: int | None = None, log_dir: str | os.PathLike | None = None,
            base: dict[str, str] | None = None) -> dict[str, str]:
    """A copy of `base` (default os.environ) with the project's ROS settings for a child process."""
    env = dict(os.environ if base is None else base)
    env.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(SHM_PROFILE))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if domain_id is not None:
        if not 1 <= int(domain_id) <= 101:
            raise ValueError(f"ROS_DOMAIN_ID {domain_id} outside 1..101 (higher ids hit ephemeral ports)")
        env["ROS_DOMAIN_ID"] = str(int(domain_id))
    if log_dir is not None:
        env["ROS_LOG_DIR"] = str(log_dir)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def run_node(name: str, make_node, setup_error: type[Exception], args: list[str] | None = None,
             threads: int = 1) -> int:
    """ros2/examples style main of a node process: the SHM profile, init, spin (`threads` > 1: a
    MultiThreadedExecutor), tear down in finally. SIGINT/SIGTERM -> 0; a `setup_error` (a bad parameter)
    -> its one line on stderr and 2. rclpy is imported here, after the profile is set."""
    import gc
    import sys
    use_shm_profile()  # before rclpy.init: Fast DDS reads it when the participant is made (docs/architecture.md#large-messages-and-shared-memory)
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
    rclpy.init(args=sys.argv if args is None else args)
    node = None
    try:
        node = make_node()
        # start-up objects (torch, the model, rclpy) leave the collector's generations, so that a collection
        # during a frame walks only what the frames made (docs/realtime.md: infra frames without it had
        # 25-33 ms outliers against 22.3-22.4 with it, 3 interleaved runs each)
        gc.collect()
        gc.freeze()
        rclpy.spin(node, executor=MultiThreadedExecutor(num_threads=threads) if threads > 1 else None)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except setup_error as e:
        print(f"{name}: {e}", file=sys.stderr)
        return 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def init_tool():
    """Init rclpy for a command-line tool (replay, record, topic): the SHM profile first, then our own
    SIGINT/SIGTERM handlers, which set the returned threading.Event so the tool can finish its file and
    exit 0 (rclpy's handlers would raise inside a callback instead)."""
    import signal
    import threading
    use_shm_profile()  # before rclpy.init: Fast DDS reads the profile when the participant is made
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    rclpy.init(args=[], signal_handler_options=SignalHandlerOptions.NO)
    return stop
