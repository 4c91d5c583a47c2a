"""The thin rclpy shell: one node per core object, conversions and QoS in one place each."""
