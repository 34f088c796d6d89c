"""The visible board: plant topics -> marker shapes and transforms (pure core, no rclpy)."""
