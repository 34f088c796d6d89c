"""kf_board_ros.model."""
