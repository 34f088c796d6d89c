"""kf_board_ros.mocap."""
