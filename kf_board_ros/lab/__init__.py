"""kf_board_ros.lab."""
