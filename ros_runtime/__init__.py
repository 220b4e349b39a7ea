"""How the project's ROS processes run: environment, QoS, parameters, logging, shared-memory clean-up. rclpy is
imported inside the functions that need it (a module import loads none, except qos: rclpy.qos); never torch.

  ros_env          the environment of every ROS process (domain, discovery range, log folder, the Fast DDS
                   profile) and run_node, the main loop of both nodes
  qos              the project's QoS profiles and rosbag2's offered_qos_profiles text
  params           node parameter tables: declare, check, runtime changes
  rate_log         rate-limited error lines
  shm_clean        removal of dead processes' Fast DDS shared-memory files
  fastdds_shm.xml  the Fast DDS profile on one host (shared memory + UDPv4); fastdds_udp.xml: UDP only (emiff link)
"""
