"""rclpy nodes, the launcher and the topic/bag tools of the avo stack."""
