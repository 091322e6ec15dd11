"""Which node serves a cell's service or action, and whether it is still on the graph (for `kalm run` and the
executive: a wait on a node that died ends naming it instead of running into its time limit).

A node that exits leaves the graph at once. One that is killed (SIGKILL, a crash) leaves it when its DDS
participant's lease runs out without an announcement: Fast DDS's default lease is 20 s; `scripts/fastdds.xml`
(set by `scripts/env.sh`) makes it 5 s, so a killed node is noticed within about 5 s.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from typing import Any

ACTION_SUFFIX = "/_action/send_goal"  # the service an action server always has
LEFT = "left the graph: it stopped or crashed"
LEFT_IN = re.compile(rf"node (\S+) \(serving (?:service|action) \S+\) {re.escape(LEFT)}")


@dataclass(frozen=True)
class Server:
    name: str  # the service or action, resolved
    node: str  # the serving node, fully qualified
    action: bool = False

    @property
    def kind(self) -> str:
        return "action" if self.action else "service"


class GraphWatch:
    """Graph queries through `node` (an rclpy node that is spun)."""

    def __init__(self, node: Any) -> None:
        self.node = node

    def nodes(self) -> set[str]:
        return {_qualified(name, ns) for name, ns in self.node.get_node_names_and_namespaces()}

    def server(self, name: str, action: bool = False) -> Server | None:
        """The node serving `name` (resolved), None when none does."""
        from rclpy.action import get_action_server_names_and_types_by_node

        for node_name, namespace in self.node.get_node_names_and_namespaces():
            if node_name == self.node.get_name() and namespace == self.node.get_namespace():
                continue
            if action:
                names = get_action_server_names_and_types_by_node(self.node, node_name, namespace)
            else:
                names = self.node.get_service_names_and_types_by_node(node_name, namespace)
            if any(found == name for found, _ in names):
                return Server(name, _qualified(node_name, namespace), action)
        return None

    def gone(self, server: Server) -> str | None:
        """Why `server` no longer serves, None while it does."""
        if server.node not in self.nodes():
            return left(server)
        if self.node.count_services(server.name + (ACTION_SUFFIX if server.action else "")) == 0:
            return f"{server.kind} {server.name} lost its server {server.node}"
        return None

    def first_gone(self, servers: list[Server]) -> tuple[Server, str] | None:
        """(server, why) for the first of `servers` that is gone, None while all serve."""
        return next(((server, why) for server in servers if (why := self.gone(server)) is not None), None)

    def watcher(self, servers: list[Server], period: float = 0.25) -> Watcher:
        return Watcher(self, servers, period)


class Watcher:
    """Why one of `servers` is gone (None while all serve), asked of the graph at most every `period` s (callers
    poll faster); once one is gone the answer stays, and `lost` is that server."""

    def __init__(self, watch: GraphWatch, servers: list[Server], period: float) -> None:
        self.watch, self.servers, self.period = watch, servers, period
        self.lost: Server | None = None
        self.why: str | None = None
        self._checked = 0.0

    def __call__(self) -> str | None:
        if self.why is None and time.monotonic() - self._checked >= self.period:
            self._checked = time.monotonic()
            self.lost, self.why = self.watch.first_gone(self.servers) or (None, None)
        return self.why


def left(server: Server) -> str:
    """What `gone` says of a server whose node left the graph (`lost_node_in` reads it back)."""
    return f"node {server.node} (serving {server.kind} {server.name}) {LEFT}"


def lost_node_in(reason: str) -> str | None:
    """The node a reason built by `left` names (the executive's result passes it on), None in any other reason."""
    found = LEFT_IN.search(reason)
    return found.group(1) if found else None


def _qualified(name: str, namespace: str) -> str:
    return f"{namespace.rstrip('/')}/{name}"
