"""kalm_msgs_py: the one place where ROS 2 messages meet numpy.

Decoders read fields only, so they accept rclpy messages and rosbags messages alike. Encoders build rclpy
messages (import of the interface packages happens lazily, on first use). Every conversion error is a
`MessageFormatError` that names the offending field.
"""

from kalm_msgs_py.errors import MessageFormatError

__all__ = ["MessageFormatError"]
