"""The test-only control_msgs / franka_msgs (tests/fake_franka_ws) are upstream Jazzy's, field for field.

tests/fake_franka_ws/upstream_signatures.json was written from the upstream releases (control_msgs 5.8.0, franka_ros2
v3.4.0) by tests/fake_franka_ws/upstream_signatures.py. Here the types as built and imported (their generated Python
classes: field names and types in wire order, explicit defaults, constants) are compared against it, the copied
files against upstream's git blob ids, and the file is checked to cover every type the bridge and the fake use.
"""

from __future__ import annotations

import ast
import hashlib
import importlib
import json
import re
from pathlib import Path

import pytest

pytest.importorskip("control_msgs.action", reason="run via scripts/run_tests.sh (builds the test-only "
                    "control_msgs / franka_msgs workspace)")

ROOT = Path(__file__).resolve().parents[3]
WORKSPACE = ROOT / "tests" / "fake_franka_ws"
UPSTREAM = json.loads((WORKSPACE / "upstream_signatures.json").read_text())
PACKAGES = ("control_msgs", "franka_msgs")
USERS = (ROOT / "kalm_cell" / "franka" / "bridge_node.py", ROOT / "tests" / "kalm_cell" / "franka" / "fake_franka.py")


def _built(name: str):
    """'franka_msgs/action/Grasp' -> the imported class."""
    package, kind, type_name = name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), type_name)


def _signature(cls) -> dict:
    """What upstream_signatures.py records, read from a generated Python message class."""
    prepared = type(cls).__prepare__(cls.__name__, ())  # rosidl_generator_py: constants and FIELD__DEFAULT values
    return {"fields": [f"{kind} {field}" for field, kind in cls.get_fields_and_field_types().items()],
            "defaults": {key[:-len("__DEFAULT")].lower(): value for key, value in prepared.items()
                         if key.endswith("__DEFAULT")},
            "constants": {key: value for key, value in prepared.items() if not key.endswith("__DEFAULT")}}


def _git_blob(path: Path) -> str:
    data = path.read_bytes()
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def test_the_signature_file_names_the_upstream_release_of_each_type():
    for package in PACKAGES:
        source = UPSTREAM["sources"][package]
        assert source["repo"].startswith("https://github.com/") and re.fullmatch(r"[0-9a-f]{40}", source["commit"])
    for name, entry in UPSTREAM["types"].items():
        package, kind, type_name = name.split("/")
        assert entry["path"] == f"{package}/{kind}/{type_name}.{kind}", name
        assert re.fullmatch(r"[0-9a-f]{40}", entry["blob"]), name


@pytest.mark.parametrize("name", sorted(UPSTREAM["types"]))
def test_built_type_matches_upstream(name):
    entry, cls = UPSTREAM["types"][name], _built(name)
    parts = {"signature": cls} if "/msg/" in name else {"goal": cls.Goal, "result": cls.Result,
                                                        "feedback": cls.Feedback}
    for part, built in parts.items():
        expected = entry if part == "signature" else entry[part]
        assert _signature(built) == {k: expected[k] for k in ("fields", "defaults", "constants")}, f"{name} {part}"
        instance = built()  # what a default-constructed message sends
        for field, value in expected["defaults"].items():
            assert getattr(instance, field) == value, f"{name} {part}.{field}"


def test_workspace_interfaces_are_byte_identical_upstream_copies():
    copied = {}
    for package in PACKAGES:
        for path in sorted((WORKSPACE / "src" / package).glob("*/*")):
            if path.parent.name in ("msg", "action", "srv"):
                copied[f"{package}/{path.parent.name}/{path.stem}"] = path
    assert set(copied) == set(UPSTREAM["types"])
    for name, path in copied.items():
        assert _git_blob(path) == UPSTREAM["types"][name]["blob"], f"{path} differs from upstream's file"


def _imported_types() -> set[str]:
    """'pkg/kind/Type' for every control_msgs / franka_msgs import of the bridge and the fake franka_ros2."""
    names = set()
    for path in USERS:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in PACKAGES:
                names |= {f"{node.module.replace('.', '/')}/{alias.name}" for alias in node.names}
    return names


def _nested(name: str) -> set[str]:
    """Types of our two packages reachable from `name`'s fields (e.g. Grasp -> GraspEpsilon)."""
    cls = _built(name)
    parts = [cls] if "/msg/" in name else [cls.Goal, cls.Result, cls.Feedback]
    found = set()
    for part in parts:
        for kind in part.get_fields_and_field_types().values():
            match = re.search(r"(\w+)/(\w+)", kind)
            if match and match.group(1) in PACKAGES:
                found |= {f"{match.group(1)}/msg/{match.group(2)}"} | _nested(f"{match.group(1)}/msg/{match.group(2)}")
    return found


def test_every_type_the_bridge_and_the_fake_use_is_checked():
    used = _imported_types()
    assert {"control_msgs/action/FollowJointTrajectory", "franka_msgs/action/ErrorRecovery"} <= used
    reachable = used | {nested for name in used for nested in _nested(name)}
    assert {"control_msgs/msg/JointTolerance", "franka_msgs/msg/GraspEpsilon"} <= reachable
    assert reachable <= set(UPSTREAM["types"]), sorted(reachable - set(UPSTREAM["types"]))
