"""kf_board_ros.ros."""
