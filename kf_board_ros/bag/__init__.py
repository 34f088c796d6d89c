"""kf_board_ros.bag."""
