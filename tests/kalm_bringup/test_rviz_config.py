"""The RViz config shows what the cell's nodes really publish: every topic it names is one of theirs."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import yaml

from kalm_cell.launcher.description import package_share, parse_launch_file
from kalm_runtime import graph_names

ROOT = Path(__file__).resolve().parents[2]
BRINGUP = ROOT / "ros2_ws" / "src" / "kalm_bringup"
RVIZ = BRINGUP / "rviz" / "kalm_cell.rviz"


def _nodes() -> dict[str, str]:
    namespace: dict = {}
    exec((BRINGUP / "kalm_bringup" / "nodes.py").read_text(), namespace)
    return namespace["NODES"]


def _launched_topics() -> set[str]:
    """The graph's shared topic names (relative: as an un-namespaced cell resolves them) plus
    <namespace>/<node name>/<private topic> of every launched node, the private topics read from the node's source
    ("~/name")."""
    topics = {f"/{value}" for name, value in vars(graph_names).items() if name.isupper() and isinstance(value, str)}
    nodes = _nodes()
    for launch in ("sim_cell.launch.yaml", "robot_cell.launch.yaml"):
        for spec in parse_launch_file(BRINGUP / "launch" / launch, {"skill_dir": "skills/x"}):
            namespace = next((a.split(":=", 1)[1] for a in spec.cmd if a.startswith("__ns:=")), "")
            module = nodes[Path(spec.cmd[0]).name].split(":")[0]
            source = Path(importlib.util.find_spec(module).origin).read_text()
            for private in re.findall(r'"~/([A-Za-z_/]+)"', source):
                topics.add(f"{namespace.rstrip('/')}/{spec.name}/{private}")
    return topics


def _rviz_topics(config: dict) -> list[str]:
    displays = config["Visualization Manager"]["Displays"]
    return [d["Topic"]["Value"] for d in displays if "Topic" in d]


def test_every_rviz_topic_is_published_by_a_launched_node():
    config = yaml.safe_load(RVIZ.read_text())
    assert config["Visualization Manager"]["Global Options"]["Fixed Frame"] == "base"
    topics = _rviz_topics(config)
    assert "/kalm/perception/markers" in topics and "/kalm/planner/markers" in topics
    unknown = sorted(set(topics) - _launched_topics())
    assert not unknown, f"{RVIZ.name} names topics no launched node publishes: {unknown}"


def test_the_rviz_config_is_installed_with_the_package():
    installed = package_share("kalm_bringup") / "rviz" / RVIZ.name
    assert installed.read_text() == RVIZ.read_text()


def test_the_rviz_config_shows_tf_and_the_robot_model():
    """TF (the bridges' base -> camera frames on /tf_static) and the robot model from /robot_description, which
    franka_bringup's robot_state_publisher latches (transient local); the sim cell publishes no description."""
    displays = {d["Class"]: d for d in yaml.safe_load(RVIZ.read_text())["Visualization Manager"]["Displays"]}
    assert displays["rviz_default_plugins/TF"]["Enabled"]
    robot = displays["rviz_default_plugins/RobotModel"]
    assert robot["Description Source"] == "Topic"
    assert robot["Description Topic"]["Value"] == "/robot_description"
    assert robot["Description Topic"]["Durability Policy"] == "Transient Local"
