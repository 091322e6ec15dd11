"""`kalm replay`: publish rosbag2 bags to the graph with their original timing and QoS.

    kalm replay BAG... [--rate R] [--loop] [--topics T ...] [--clock] [--duration S] [--allow-live-topics]

Works for our demos (`kalm record`) and for bags recorded with `ros2 bag record` on a real cell (realsense2 /
franka_ros2 names): messages are published as the bag's serialized bytes (no decode, no re-encode), each at its
recorded offset from the bag's first message divided by --rate, on a publisher with the QoS the recording's
publishers offered (reliable / transient-local only when every recorded publisher offered it, as `ros2 bag
play` does). Several bags play one after another; --loop repeats them. A topic whose message type has no Python
package here (e.g. franka_msgs under pip ROS) is skipped with a warning naming it; `/tf_static` (tf2_msgs, built in
ros2_ws where the distribution lacks it) plays latched, as recorded.

Replay knows the cell: a topic that a live publisher already serves (a running sim cell's camera, joint states,
`/tf_static`, `/clock`) is refused, before anything is published and whenever such a publisher appears while the
bags play, naming the topics and their nodes: the cell's readers would take the bag's messages and the live ones
alike (perception detecting in a recorded frame while the arm stands elsewhere). `--allow-live-topics` publishes
anyway, with a warning. `/rosout` and `/parameter_events`, which every node publishes, are not checked.
Progress shows while a bag plays: a bar on a terminal, else a line every PROGRESS_PERIOD s.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from itertools import takewhile
from pathlib import Path
from typing import Any

from kalm_runtime.errors import CliError

# Topics every ROS node publishes: never a collision.
SHARED_TOPICS = frozenset({"/rosout", "/parameter_events"})
DISCOVERY = 1.5  # s the graph is given to show its live publishers before the first check
CHECK_PERIOD = 1.0  # s between checks for live publishers while the bags play
PROGRESS_PERIOD = 1.0  # s between progress lines when stderr is not a terminal
UNKNOWN_NODE = "_NODE_NAME_UNKNOWN_"  # rmw's name for an endpoint whose node is not discovered yet
NAME_WAIT = 3.0  # s to wait for the name of a live publisher's node
# Interface packages ros2_ws builds (tf2_msgs only where the distribution lacks it): missing means not built.
WORKSPACE_INTERFACES = frozenset({"kalm_msgs", "tf2_msgs"})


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
            from kalm_msgs_py.interfaces import FIX

            self.skipped[info.topic] = info.msgtype
            fix = FIX if info.msgtype.split("/")[0] in WORKSPACE_INTERFACES else "install its interface package"
            self.node.get_logger().warning(f"skipping {info.topic}: message type {info.msgtype} is not installed "
                                           f"({fix})")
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

    def play(self, messages: Iterator[BagMessage], rate: float, bag_start_ns: int,
             on_message: Callable[[float, int], None] | None = None,
             guard: Callable[[], None] | None = None) -> int:
        """Publish at original timing / rate; returns the number of messages published. `on_message(offset_s,
        published)` after each message; `guard()` (which raises to stop) at most every CHECK_PERIOD s, also while
        waiting for the next message."""
        from kalm_msgs_py.stamps import seconds_to_time

        started = time.monotonic()
        published = 0
        checked = started
        for message in messages:
            due = started + message.offset_ns * 1e-9 / rate
            while (delay := due - time.monotonic()) > 0:
                if guard is not None and time.monotonic() - checked >= CHECK_PERIOD:
                    guard()
                    checked = time.monotonic()
                time.sleep(min(delay, CHECK_PERIOD))
            if guard is not None and time.monotonic() - checked >= CHECK_PERIOD:
                guard()
                checked = time.monotonic()
            publisher = self.publishers.get(message.topic)
            if publisher is None:
                continue
            if self.clock is not None:
                from rosgraph_msgs.msg import Clock

                self.clock.publish(Clock(clock=seconds_to_time((bag_start_ns + message.offset_ns) * 1e-9)))
            publisher.publish(message.data)  # rclpy publishes serialized bytes as they are
            published += 1
            if on_message is not None:
                on_message(message.offset_ns * 1e-9, published)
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


def live_publishers(node: Any, topics: Sequence[str]) -> dict[str, list[str]]:
    """topic -> the nodes (fully qualified) other than `node` that publish it on the graph now; topics without
    one, and SHARED_TOPICS, are left out."""
    own = (node.get_name(), node.get_namespace())
    found: dict[str, list[str]] = {}
    for topic in topics:
        if topic in SHARED_TOPICS:
            continue
        nodes = sorted({f"{info.node_namespace.rstrip('/')}/{info.node_name}"
                        for info in node.get_publishers_info_by_topic(topic)
                        if (info.node_name, info.node_namespace) != own})
        if nodes:
            found[topic] = nodes
    return found


def live_topics_problem(live: dict[str, list[str]], topics: Sequence[str]) -> str:
    """Why replay refuses `live` (from live_publishers) and what to do instead."""
    served = "; ".join(f"{topic} (by {', '.join(nodes)})" for topic, nodes in live.items())
    others = [topic for topic in topics if topic not in live]
    leave_out = f"replay only the others (--topics {' '.join(others)}), " if others else ""
    return (f"live publishers already serve {served}: the bag's messages would mix with theirs (a running cell "
            f"acts on both). Stop those nodes, {leave_out}or pass --allow-live-topics to publish anyway")


class LiveTopicGuard:
    """Raises CliError (live_topics_problem) once a node other than the replay's publishes one of `topics`; with
    `allow`, warns once per topic and node instead."""

    def __init__(self, node: Any, topics: Sequence[str], allow: bool) -> None:
        self.node, self.topics, self.allow = node, list(topics), allow
        self._warned: set[tuple[str, str]] = set()

    def __call__(self) -> None:
        live = live_publishers(self.node, self.topics)
        deadline = time.monotonic() + NAME_WAIT
        while any(UNKNOWN_NODE in name for nodes in live.values() for name in nodes) and time.monotonic() < deadline:
            time.sleep(0.1)  # an endpoint is discovered before its node's name: wait for the name
            live = live_publishers(self.node, self.topics)
        if live and not self.allow:
            raise CliError(live_topics_problem(live, self.topics))
        for topic, nodes in live.items():
            new = [n for n in nodes if (topic, n) not in self._warned]
            if new:
                self._warned.update((topic, n) for n in new)
                self.node.get_logger().warning(f"{topic}: publishing alongside live publisher(s) {', '.join(new)} "
                                               "(--allow-live-topics)")

    def settle(self, since: float) -> None:
        """Check until DISCOVERY s have passed since `since` (time.monotonic): the graph's publishers are
        discovered over that time; raises at the first live one."""
        while True:
            self()
            if time.monotonic() - since >= DISCOVERY:
                return
            time.sleep(0.1)


class PlayProgress:
    """Where a bag is while it plays: a tqdm bar on a terminal, else a line every PROGRESS_PERIOD s; the
    "published N message(s)" line after each pass (with --loop only a line per PROGRESS_PERIOD, no line per pass)."""

    def __init__(self, loop: bool, tty: bool | None = None) -> None:
        self.loop = loop
        self.tty = sys.stderr.isatty() if tty is None else tty
        self.passes = 0
        self.total = 0
        self._bar = None
        self._name, self._length, self._last = "", 0.0, 0.0

    def start(self, name: str, length_s: float) -> None:
        self.passes += 1
        self._name, self._length, self._last = name, length_s, time.monotonic()
        if self.tty:
            from tqdm import tqdm

            desc = f"{name} (pass {self.passes})" if self.loop else name
            self._bar = tqdm(total=round(length_s, 2), desc=desc, unit="s", leave=not self.loop,
                             bar_format="{desc}: {n:.1f}/{total:.1f} s |{bar}| {postfix} [{elapsed}]")

    def update(self, offset_s: float, published: int) -> None:
        if self._bar is not None:
            self._bar.n = round(min(offset_s, self._length), 2)
            if time.monotonic() - self._last >= 0.1:
                self._last = time.monotonic()
                self._bar.set_postfix_str(f"{published} msgs")  # refreshes the bar
        elif time.monotonic() - self._last >= PROGRESS_PERIOD:
            self._last = time.monotonic()
            where = f" (pass {self.passes}, {self.total + published} messages in all)" if self.loop else ""
            print(f"{self._name}: {min(offset_s, self._length):.1f}/{self._length:.1f} s, {published} message(s)"
                  f"{where}", file=sys.stderr, flush=True)

    def finish(self, path: Path, count: int) -> None:
        self.total += count
        if self._bar is not None:
            self._bar.n = self._bar.total
            self._bar.set_postfix_str(f"{count} msgs")
            self._bar.close()
            self._bar = None
        if not self.loop:
            print(f"{path}: published {count} message(s)", flush=True)


def bag_length(reader: Any, limit_ns: int | None) -> float:
    """Seconds from the bag's first message to its last (to `limit_ns` when given)."""
    length = max(0, int(reader.end_time) - int(reader.start_time))
    return 1e-9 * (length if limit_ns is None else min(length, limit_ns))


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
    parser.add_argument("--allow-live-topics", action="store_true",
                        help="publish also onto topics that live publishers already serve (default: refuse, naming "
                             "them; e.g. a running sim cell's camera and joint states)")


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
        plans.append((path, bag_topics(reader, args.topics, path), reader.start_time, bag_length(reader, limit_ns)))
        reader.close()

    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node(f"kalm_replay_{os.getpid()}", context=context)  # its own name: its publishers are
    created = time.monotonic()                                              # told apart from another replay's
    try:
        player = Player(node, args.clock)
        for _path, infos, _start, _length in plans:
            for info in infos:
                player.add(info)
        if not player.publishers:
            raise CliError(f"nothing to publish: every selected topic's type is missing ({player.skipped})")
        guard = LiveTopicGuard(node, [*player.publishers, *(["/clock"] if args.clock else [])],
                               args.allow_live_topics)
        guard.settle(created)
        player.wait_for_subscribers(args.wait)
        progress = PlayProgress(args.loop)
        while True:
            for path, infos, start, length in plans:
                reader = _open(path)
                began = time.monotonic()
                progress.start(path.name, length)
                try:
                    messages = bag_messages(reader, [i.topic for i in infos], path)
                    if limit_ns is not None:
                        messages = takewhile(lambda m: m.offset_ns <= limit_ns, messages)
                    count = player.play(messages, args.rate, start, progress.update, guard)
                finally:
                    reader.close()
                if args.duration is not None:  # a pass lasts its duration, also when it ends on an early message
                    time.sleep(max(0.0, began + args.duration / args.rate - time.monotonic()))
                progress.finish(path, count)
            if not args.loop:
                break
        for topic in player.wait_for_delivery():
            node.get_logger().warning(f"{topic}: a reader had not acknowledged every message when replay ended")
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
    return 0
