"""EMIFF core: geometry, DAIR-V2X-C reader, model, training and evaluation. Never imports rclpy."""
