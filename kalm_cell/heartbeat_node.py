"""kalm_heartbeat: a liveness beacon for the cell graph.

Publishes `~/heartbeat` (std_msgs/String, JSON: node, label, sequence, uptime) every `period` seconds, so a
monitor (or a test) can see which node sets are up and with which parameters they were launched.
"""

from __future__ import annotations

import json
import time

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from std_msgs.msg import String

from kalm_runtime.node_runtime import run_node


class HeartbeatNode(Node):
    def __init__(self) -> None:
        super().__init__("kalm_heartbeat")
        self.declare_parameter("period", 1.0, ParameterDescriptor(description="seconds between beats"))
        self.declare_parameter("label", "", ParameterDescriptor(description="free text identifying the node set"))
        period = float(self.get_parameter("period").value)
        if period <= 0:
            raise ValueError(f"parameter 'period' must be > 0, got {period}")
        self._label = str(self.get_parameter("label").value)
        self._started = time.monotonic()
        self._sequence = 0
        self._publisher = self.create_publisher(String, "~/heartbeat", 10)
        self.create_timer(period, self._beat)
        self.get_logger().info(f"up: label='{self._label}' period={period}")

    def _beat(self) -> None:
        self._sequence += 1
        payload = {"node": self.get_fully_qualified_name(), "label": self._label, "sequence": self._sequence,
                   "uptime": round(time.monotonic() - self._started, 3)}
        self._publisher.publish(String(data=json.dumps(payload)))


def main() -> int:
    return run_node(HeartbeatNode)
