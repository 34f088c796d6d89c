"""kf_board_ros.ev3."""
