"""The couch suite's contract: names, QoS, frames, joints and message conversions.

Standard ROS 2 messages only. `names` and `checks` are plain Python/numpy; `conversions`
imports message classes but not rclpy; `qos`, `contract` and `node_support` need rclpy.
"""
