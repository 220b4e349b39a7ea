"""The wire: feature frame codec and ROS message <-> array conversions. numpy and ROS message types only, never torch."""
