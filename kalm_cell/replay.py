"""`kalm replay`: publish rosbag2 bags to the graph with their original timing and QoS.

    kalm replay BAG... [--rate R] [--loop] [--topics T ...] [--clock] [--duration S]

Works for our demos (`kalm record`) and for bags recorded with `ros2 bag record` on a real cell (realsense2 /
franka_ros2 names): messages are published as the bag's serialized bytes (no decode, no re-encode), each at its
recorded offset from the bag's first message divided by --rate, on a publisher with the QoS the recording's
publishers offered (reliable / transient-local only when every recorded publisher offered it, as `ros2 bag
play` does). Several bags play one after another; --loop repeats them. A topic whose message type has no Python
package here (e.g. franka_msgs under pip ROS) is skipped with a warning naming it.
"""

from __future__ import annotations

import argparse
import importlib
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from itertools import takewhile
from pathlib import Path
from typing import Any

from kalm_runtime.errors import CliError


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    msgtype: str  # e.g. sensor_msgs/msg/Image
    reliable: bool
    transient_local: bool
    depth: int


@dataclass(frozen=True)
class BagMessage:
    topic: str
    offset_ns: int  # from the bag's first message
    data: bytes  # CDR as recorded


def bag_paths(specs: Sequence[str | Path]) -> list[Path]:
    """Bag directories (with metadata.yaml) or folders of them, in the given order (folders sorted by name)."""
    paths: list[Path] = []
    for spec in specs:
        path = Path(spec)
        if not path.exists():
            raise CliError(f"{path}: no such bag")
        if path.is_file() or (path / "metadata.yaml").is_file():
            paths.append(path)
            continue
        found = sorted(p for p in path.iterdir() if (p / "metadata.yaml").is_file())
        if not found:
            raise CliError(f"{path}: is neither a rosbag2 (no metadata.yaml) nor a folder of them")
        paths.extend(found)
    return paths


def _open(path: Path) -> Any:
    from kalm_msgs_py import MessageFormatError
    from kalm_msgs_py.bags import open_bag

    try:
        return open_bag(path)
    except MessageFormatError as exc:
        raise CliError(f"{exc}; the bag looks truncated or damaged (was its recording interrupted?)") from None


def _qos_flags(profiles: Sequence[Any]) -> tuple[bool, bool, int]:
    """(reliable, transient_local, depth) that every recorded publisher's offered QoS can serve."""
    from rosbags.interfaces import QosDurability, QosReliability

    if not profiles:
        return True, False, 10
    reliable = all(p.reliability == QosReliability.RELIABLE for p in profiles)
    latched = all(p.durability == QosDurability.TRANSIENT_LOCAL for p in profiles)
    depth = max(int(p.depth) for p in profiles) or 10
    return reliable, latched, depth


def bag_topics(reader: Any, wanted: Sequence[str] | None, bag: Path) -> list[TopicInfo]:
    """The bag's topics (only `wanted` when given; a wanted topic missing from the bag is an error)."""
    connections = list(reader.connections)
    available = sorted({c.topic for c in connections})
    if wanted:
        missing = [t for t in wanted if t not in available]
        if missing:
            raise CliError(f"{bag}: topic(s) {missing} not in the bag (topics: {', '.join(available)})")
    infos: dict[str, TopicInfo] = {}
    for connection in connections:
        if wanted and connection.topic not in wanted:
            continue
        profiles = list(getattr(connection.ext, "offered_qos_profiles", []) or [])
        reliable, latched, depth = _qos_flags(profiles)
        infos.setdefault(connection.topic, TopicInfo(connection.topic, connection.msgtype, reliable, latched, depth))
    return list(infos.values())


def bag_messages(reader: Any, topics: Sequence[str], bag: Path) -> Iterator[BagMessage]:
    """The selected topics' messages in time order with offsets from the bag's first message."""
    connections = [c for c in reader.connections if c.topic in set(topics)]
    first: int | None = None
    count = 0
    try:
        for connection, timestamp, data in reader.messages(connections=connections):
            first = timestamp if first is None else first
            count += 1
            yield BagMessage(connection.topic, timestamp - first, bytes(data))
    except CliError:
        raise
    except Exception as exc:  # rosbags raises several unrelated types on damaged data
        raise CliError(f"{bag}: damaged after {count} message(s) ({type(exc).__name__}: {exc})") from None


def message_class(msgtype: str) -> type | None:
    """The rclpy message class of 'pkg/msg/Name', or None when its package is not installed."""
    package, kind, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    except (ImportError, AttributeError):
        return None


class Player:
    """Publishers for the bags' topics on one rclpy node, and the timed publishing loop."""

    def __init__(self, node: Any, publish_clock: bool):
        self.node = node
        self.publishers: dict[str, Any] = {}
        self.skipped: dict[str, str] = {}
        self.clock = None
        if publish_clock:
            from rosgraph_msgs.msg import Clock

            self.clock = node.create_publisher(Clock, "/clock", 10)

    def add(self, info: TopicInfo) -> None:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        if info.topic in self.publishers or info.topic in self.skipped:
            return
        cls = message_class(info.msgtype)
        if cls is None:
            self.skipped[info.topic] = info.msgtype
            self.node.get_logger().warning(f"skipping {info.topic}: message type {info.msgtype} is not installed")
            return
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=info.depth,
                         reliability=ReliabilityPolicy.RELIABLE if info.reliable else ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL if info.transient_local
                         else DurabilityPolicy.VOLATILE)
        self.publishers[info.topic] = self.node.create_publisher(cls, info.topic, qos)

    def wait_for_subscribers(self, timeout: float) -> bool:
        """Wait up to `timeout` s until every publisher is matched (volatile messages sent earlier are lost)."""
        deadline = time.monotonic() + max(0.0, timeout)
        while True:
            if all(p.get_subscription_count() > 0 for p in self.publishers.values()):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.05)

    def play(self, messages: Iterator[BagMessage], rate: float, bag_start_ns: int) -> int:
        """Publish at original timing / rate; returns the number of messages published."""
        from kalm_msgs_py.stamps import seconds_to_time

        started = time.monotonic()
        published = 0
        for message in messages:
            due = started + message.offset_ns * 1e-9 / rate
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            publisher = self.publishers.get(message.topic)
            if publisher is None:
                continue
            if self.clock is not None:
                from rosgraph_msgs.msg import Clock

                self.clock.publish(Clock(clock=seconds_to_time((bag_start_ns + message.offset_ns) * 1e-9)))
            publisher.publish(message.data)  # rclpy publishes serialized bytes as they are
            published += 1
        return published

    def wait_for_delivery(self, timeout: float = 10.0) -> list[str]:
        """Until reliable readers have acknowledged what was sent (the last messages are otherwise lost when the
        process exits right after publishing them), at most `timeout` s in all; the topics still unacknowledged.
        Not 2 s: a sample lost on a loaded machine is sent again on the writer's next heartbeat (Fast DDS: every
        3 s), and a 2 s wait lost a bag's last joint states in a test run. Returns at once when all are acked."""
        from rclpy.duration import Duration

        deadline = time.monotonic() + timeout
        pending = []
        for topic, publisher in self.publishers.items():
            left = max(0.0, deadline - time.monotonic())
            if not publisher.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
                pending.append(topic)
        return pending


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bags", nargs="+", help="rosbag2 directories (MCAP or sqlite3), or folders of them")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1)")
    parser.add_argument("--loop", action="store_true", help="play the bags again and again until Ctrl-C")
    parser.add_argument("--topics", nargs="+", default=None, help="only these topics (default: all)")
    parser.add_argument("--clock", action="store_true", help="also publish the bag's time on /clock")
    parser.add_argument("--duration", type=float, default=None,
                        help="play only each bag's first DURATION s (as ros2 bag play --playback-duration)")
    parser.add_argument("--wait", type=float, default=1.0,
                        help="s to wait at most for every topic to have a subscriber before playing (default 1)")


def run(args: argparse.Namespace) -> int:
    if not args.rate > 0:
        raise CliError(f"--rate must be > 0, got {args.rate}")
    if args.duration is not None and not args.duration > 0:
        raise CliError(f"--duration must be > 0 s, got {args.duration}")
    limit_ns = None if args.duration is None else int(args.duration * 1e9)
    paths = bag_paths(args.bags)
    plans = []
    for path in paths:  # open everything first: a bad bag fails before anything is published
        reader = _open(path)
        plans.append((path, bag_topics(reader, args.topics, path), reader.start_time))
        reader.close()

    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("kalm_replay", context=context)
    try:
        player = Player(node, args.clock)
        for _path, infos, _start in plans:
            for info in infos:
                player.add(info)
        if not player.publishers:
            raise CliError(f"nothing to publish: every selected topic's type is missing ({player.skipped})")
        player.wait_for_subscribers(args.wait)
        while True:
            for path, infos, start in plans:
                reader = _open(path)
                began = time.monotonic()
                try:
                    messages = bag_messages(reader, [i.topic for i in infos], path)
                    if limit_ns is not None:
                        messages = takewhile(lambda m: m.offset_ns <= limit_ns, messages)
                    count = player.play(messages, args.rate, start)
                finally:
                    reader.close()
                if args.duration is not None:  # a pass lasts its duration, also when it ends on an early message
                    time.sleep(max(0.0, began + args.duration / args.rate - time.monotonic()))
                print(f"{path}: published {count} message(s)")
            if not args.loop:
                break
        for topic in player.wait_for_delivery():
            node.get_logger().warning(f"{topic}: a reader had not acknowledged every message when replay ended")
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
    return 0
