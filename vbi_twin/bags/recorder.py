"""Recording for the ROS nodes: :class:`BagRecorder` (atomic rosbag2 writer, lazy open, no rclpy needed
unless rclpy messages are passed) — ``BagRecorder(path).write_message(topic, msg)`` … ``close()``."""

from .io import BagRecorder, rclpy_msgtype

__all__ = ['BagRecorder', 'rclpy_msgtype']
