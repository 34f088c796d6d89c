"""kf_board_ros.mocap: OptiTrack ingest (NatNet codec/client, emulator, Motive CSV takes).

Pure Python, no rclpy; the ROS shell is kf_board_ros.ros.mocap_node.  See docs/mocap.md.
"""
