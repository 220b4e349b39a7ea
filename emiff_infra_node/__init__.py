"""The infrastructure node: a thin rclpy shell (node.py) around emiff_core's InfraHalf (core.py).

    python -m emiff_infra_node --ros-args -p checkpoint:=CK.pt -p preset:=lite -p device:=cpu -p wire:=fp32
"""
