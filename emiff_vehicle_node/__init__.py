"""The vehicle node: a thin rclpy shell (node.py) around emiff_core's VehicleHalf (core.py) and the
feature pairing rule (pairing.py).

    python -m emiff_vehicle_node --ros-args -p checkpoint:=CK.pt -p preset:=lite -p max_age_ms:=200 -p wait_ms:=300
"""
