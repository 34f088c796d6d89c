"""kf_board_ros.ident."""
