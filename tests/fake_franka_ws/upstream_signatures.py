"""Write upstream_signatures.json: the field signatures of the upstream interfaces this workspace copies.

Run (with the two upstream git repositories cloned or mirrored somewhere):
    python tests/fake_franka_ws/upstream_signatures.py --control-msgs-git DIR --franka-msgs-git DIR
Each interface is read with `git show <commit>:<path>` from the upstream release named in SOURCES and parsed with
rosidl_adapter (the parser the ROS 2 build uses), so the JSON records upstream's definitions, not this
workspace's copies; tests/kalm_cell/franka/test_interface_signatures.py compares the built types against it.
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

from rosidl_adapter.parser import MessageSpecification, Type, parse_action_string, parse_message_string

OUTPUT = Path(__file__).with_name("upstream_signatures.json")
SOURCES = {
    "control_msgs": {"repo": "https://github.com/ros-controls/control_msgs", "ref": "5.8.0 (tag; head of branch "
                     "jazzy, the Jazzy release)", "commit": "f901df2662f22a39a06aa04a85a34602c47e3cc0",
                     "interfaces": ["msg/JointTolerance.msg", "msg/JointComponentTolerance.msg",
                                    "msg/GripperCommand.msg", "action/FollowJointTrajectory.action",
                                    "action/GripperCommand.action"]},
    "franka_msgs": {"repo": "https://github.com/frankarobotics/franka_ros2 (was frankaemika/franka_ros2)",
                    "ref": "v3.4.0 (tag; head of branch jazzy)", "commit": "29cb85a677b8f08888a0eb6f553ba89666ef64f7",
                    "interfaces": ["msg/GraspEpsilon.msg", "action/Move.action", "action/Grasp.action",
                                   "action/Homing.action", "action/ErrorRecovery.action"]},
}
# .msg primitive -> the name rosidl_generator_py's get_fields_and_field_types() gives it
IDL_NAMES = {"bool": "boolean", "byte": "octet", "char": "uint8", "float32": "float", "float64": "double"}


def type_name(field_type: Type) -> str:
    """A .msg field type as the generated Python classes spell it (e.g. sequence<control_msgs/JointTolerance>)."""
    if field_type.is_primitive_type():
        base = IDL_NAMES.get(field_type.type, field_type.type)
        if field_type.string_upper_bound is not None:
            base = f"{base}<{field_type.string_upper_bound}>"
    else:
        base = f"{field_type.pkg_name}/{field_type.type}"
    if not field_type.is_array:
        return base
    if field_type.array_size is None:
        return f"sequence<{base}>"
    if field_type.is_upper_bound:
        return f"sequence<{base}, {field_type.array_size}>"
    return f"{base}[{field_type.array_size}]"


def signature(spec: MessageSpecification) -> dict:
    """Fields in wire order ("TYPE NAME"), explicit defaults, constants."""
    return {"fields": [f"{type_name(f.type)} {f.name}" for f in spec.fields],
            "defaults": {f.name: f.default_value for f in spec.fields if f.default_value is not None},
            "constants": {c.name: c.value for c in spec.constants}}


def git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", f"--git-dir={repo}", *args], check=True, capture_output=True, text=True).stdout


def describe(package: str, repo: Path) -> dict:
    source = SOURCES[package]
    prefix = f"{package}/"  # both upstream repositories keep the package in a folder of its name
    types = {}
    for interface in source["interfaces"]:
        kind, file_name = interface.split("/")
        name = file_name.rsplit(".", 1)[0]
        path = prefix + interface
        text = git(repo, "show", f"{source['commit']}:{path}")
        entry = {"path": path, "blob": git(repo, "rev-parse", f"{source['commit']}:{path}").strip()}
        if kind == "msg":
            entry.update(signature(parse_message_string(package, name, text)))
        else:
            action = parse_action_string(package, name, text)
            entry.update(goal=signature(action.goal), result=signature(action.result),
                         feedback=signature(action.feedback))
        types[f"{package}/{kind}/{name}"] = entry
    return types


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--control-msgs-git", type=Path, required=True, help="git dir of ros-controls/control_msgs")
    parser.add_argument("--franka-msgs-git", type=Path, required=True, help="git dir of franka_ros2")
    args = parser.parse_args()
    repos = {"control_msgs": args.control_msgs_git, "franka_msgs": args.franka_msgs_git}
    document = {
        "about": "Field signatures of the upstream Jazzy interfaces copied into tests/fake_franka_ws/src, written by "
                 "tests/fake_franka_ws/upstream_signatures.py from the commits below. blob = git blob id of the "
                 "upstream file (the copy must be byte-identical).",
        "sources": {p: {k: v for k, v in s.items() if k != "interfaces"} for p, s in SOURCES.items()},
        "types": {name: entry for package, repo in repos.items() for name, entry in describe(package, repo).items()},
    }
    OUTPUT.write_text(json.dumps(document, indent=1) + "\n")
    print(f"wrote {OUTPUT} ({len(document['types'])} types)")


if __name__ == "__main__":
    main()
