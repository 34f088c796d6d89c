"""kf_board_ros.doctor."""
