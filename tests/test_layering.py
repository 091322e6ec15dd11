"""The house's floors hold: imports only go down (docs/architecture.md, "Layout").

Every module's imports are read with `ast` (function-level imports included), so a lazy import cannot hide an
upward one.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

GROUND = ("kalm_msgs", "kalm_msgs_py", "kalm_runtime")
MIDDLE = ("kalm_perception", "kalm_policy", "kalm_planner", "kalm_envs")
TOP = ("kalm_cell",)

# What each package may import of ours (besides itself). Middle-floor packages may use each other's cores, never
# each other's nodes (checked apart, by NODE_MODULES).
ALLOWED: dict[str, tuple[str, ...]] = {
    "kalm_msgs_py": ("kalm_msgs",),
    "kalm_runtime": ("kalm_msgs", "kalm_msgs_py"),
    **{package: (*GROUND, *MIDDLE) for package in MIDDLE},
    "kalm_cell": (*GROUND, *MIDDLE),
    "benchmarks": (*GROUND, *MIDDLE, *TOP),
}
OURS = (*GROUND, *MIDDLE, *TOP, "benchmarks", "tests", "scripts", "kalm_bringup")


def is_node_module(module: str) -> bool:
    """A ROS node wrapper: `<package>.node`, `<package>.<x>_node` or `<package>.<sub>.node`."""
    last = module.rsplit(".", 1)[-1]
    return last == "node" or last.endswith("_node")


def imported_modules(source: str, module: str) -> list[tuple[int, str]]:
    """(line, absolute module name) for every import in `source`, relative imports resolved against `module`."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = module.split(".")[: -node.level]
                base = ".".join([*parent, base] if base else parent)
            found.append((node.lineno, base))
            # `from kalm_x import node` imports the module kalm_x.node
            found += [(node.lineno, f"{base}.{alias.name}") for alias in node.names]
    return found


def violations(source: str, module: str) -> list[str]:
    """Upward or sideways-into-a-node imports of `module` (a dotted name), as readable lines."""
    package = module.split(".")[0]
    allowed = ALLOWED.get(package)
    if allowed is None:
        return []
    problems = []
    for line, target in imported_modules(source, module):
        top = target.split(".")[0]
        if top not in OURS or top == package:
            continue
        if top not in allowed:
            problems.append(f"{module}:{line} imports {target} (a {package} module may import only {allowed})")
        elif top in MIDDLE and package in MIDDLE and is_node_module(target):
            problems.append(f"{module}:{line} imports another core's node {target}")
    return problems


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def packaged_tops() -> list[str]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return [pattern.rstrip("*") for pattern in config["tool"]["setuptools"]["packages"]["find"]["include"]]


def test_every_packaged_top_level_has_a_floor():
    for top in packaged_tops():
        assert top in ALLOWED, f"{top} is packaged (pyproject.toml) but has no floor in tests/test_layering.py"


def test_no_module_imports_upward():
    problems = []
    for package in ALLOWED:
        for path in sorted((ROOT / package).rglob("*.py")):
            problems += violations(path.read_text(), module_name(path))
    assert not problems, "imports that run upward:\n" + "\n".join(problems)


def test_the_check_catches_an_upward_import():
    assert violations("from kalm_cell.sim import camera\n", "kalm_perception.features")
    assert violations("def f():\n    import kalm_cell.cli\n", "kalm_policy.train")
    assert violations("from kalm_perception import geometry\n", "kalm_runtime.compute")
    assert violations("from kalm_policy import node\n", "kalm_planner.feasibility")
    assert violations("from .. import record\n", "kalm_msgs_py.x") == []  # resolves to kalm_msgs_py itself
    assert not violations("from kalm_runtime.compute import parallel_map\n", "kalm_perception.registration")
    assert not violations("from kalm_planner.description import load\n", "kalm_perception.skill")
