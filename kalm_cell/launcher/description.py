"""Parse a ROS 2 YAML launch file into the processes to run (pure: starts nothing).

Supported (the subset our launch files use, same syntax as `ros2 launch`): actions `arg`, `let`, `include`
(with `arg`), `node` (`pkg`, `exec`, `name`, `namespace`, `param` (`name`/`value` or `from`), `remap`, `args`,
`ros_args`, `output`, `on_exit: shutdown`), `executable` (`cmd`, `name`, `on_exit`); substitutions `$(var NAME)`,
`$(env NAME [DEFAULT])`, `$(find-pkg-share PKG)`, `$(dirname)`. Anything else (an action, a key of a node or
executable, a substitution) is a one-line error naming the file and what it does not support.
"""

from __future__ import annotations

import difflib
import os
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

SUBSTITUTION = re.compile(r"\$\(([^()]*)\)")
# Only keys the runner honours: an ignored one (`respawn: "true"`, `cwd`) would silently run something else than
# the file says. `output` is accepted because every process's output is shown, prefixed.
NODE_KEYS = {"pkg", "exec", "name", "namespace", "param", "remap", "args", "ros_args", "output", "on_exit"}
EXECUTABLE_KEYS = {"cmd", "name", "output", "on_exit"}


class LaunchFileError(Exception):
    """A launch file (or its arguments) cannot be used; the message names the file and the problem."""


@dataclass
class ProcessSpec:
    name: str
    cmd: list[str]
    required: bool = False
    source: str = ""  # file the action came from
    node: str = ""  # the fully qualified ROS node name, when the launch file names the node


@dataclass
class _Context:
    file: Path
    variables: dict[str, str]
    declared: dict[str, str | None] = field(default_factory=dict)


def parse_launch_file(path: str | Path, arguments: dict[str, str] | None = None) -> list[ProcessSpec]:
    """All processes of `path` (includes expanded), with `arguments` (name:=value) applied."""
    path = Path(path).resolve()
    arguments = dict(arguments or {})
    _refuse_unknown_arguments(path, arguments)
    context = _Context(file=path, variables={})
    processes = _parse_file(context, arguments, top_level=True)
    return processes


def _parse_file(context: _Context, arguments: dict[str, str], top_level: bool) -> list[ProcessSpec]:
    actions = _load_actions(context.file)
    processes: list[ProcessSpec] = []
    for index, action in enumerate(actions):
        where = f"{context.file}: action {index + 1}"
        if not isinstance(action, dict) or len(action) != 1:
            raise LaunchFileError(f"{where}: each entry under 'launch' must be a mapping with one key "
                                  "(arg, let, include, node, executable)")
        kind, body = next(iter(action.items()))
        handler = _HANDLERS.get(kind)
        if handler is None:
            raise LaunchFileError(f"{where}: unsupported action '{kind}' (supported: {', '.join(_HANDLERS)})")
        if not isinstance(body, dict):
            raise LaunchFileError(f"{where}: '{kind}' must be a mapping")
        processes += handler(context, body, arguments, f"{where} ({kind})")
    if top_level:
        _unknown_arguments_error(context.file, arguments, context.declared)
    return processes


def _refuse_unknown_arguments(path: Path, arguments: dict[str, str]) -> None:
    """A given argument the file does not declare is an error before anything else is read: a typo'd
    `skil_dir:=` would otherwise surface as "launch argument 'skill_dir' has no default"."""
    try:
        actions = _load_actions(path)
    except LaunchFileError:
        return  # the parse names the problem
    declared = [str(body["name"]) for action in actions if isinstance(action, dict) and len(action) == 1
                for kind, body in action.items() if kind == "arg" and isinstance(body, dict) and "name" in body]
    _unknown_arguments_error(path, arguments, declared)


def _unknown_arguments_error(path: Path, arguments: dict[str, str], declared) -> None:
    unknown = sorted(set(arguments) - set(declared))
    if not unknown:
        return
    closest = {name: close[0] for name in unknown
               if (close := difflib.get_close_matches(name, list(declared), n=1, cutoff=0.6))}
    if len(unknown) == 1 and closest:
        hint = f": did you mean {closest[unknown[0]]}:=?"
    else:
        hint = "".join(f"; for {name}:= did you mean {close}:=?" for name, close in closest.items())
    listed = ", ".join(sorted(declared)) or "none"
    raise LaunchFileError(f"{path}: unknown launch argument(s) {unknown}{hint} (declared: {listed})")


def _load_actions(path: Path) -> list[Any]:
    try:
        document = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise LaunchFileError(f"{path}: launch file not found") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" line {mark.line + 1}" if mark else ""
        raise LaunchFileError(f"{path}:{line} is not valid YAML ({getattr(exc, 'problem', exc)})") from None
    if not isinstance(document, dict) or not isinstance(document.get("launch"), list):
        raise LaunchFileError(f"{path}: a YAML launch file must have a top-level 'launch:' list")
    return document["launch"]


def _arg(context: _Context, body: dict, arguments: dict[str, str], where: str) -> list[ProcessSpec]:
    name = _required(body, "name", where)
    default = body.get("default")
    value = arguments.get(name, None if default is None else substitute(str(default), context, where))
    context.declared[name] = value
    if value is None:
        raise LaunchFileError(f"{where}: launch argument '{name}' has no default: give {name}:=VALUE")
    context.variables[name] = value
    return []


def _let(context: _Context, body: dict, arguments: dict[str, str], where: str) -> list[ProcessSpec]:
    context.variables[_required(body, "name", where)] = substitute(str(_required(body, "value", where)),
                                                                     context, where)
    return []


def _include(context: _Context, body: dict, arguments: dict[str, str], where: str) -> list[ProcessSpec]:
    target = Path(substitute(str(_required(body, "file", where)), context, where))
    if not target.is_absolute():
        target = context.file.parent / target
    passed = {}
    for item in body.get("arg", []) or []:
        if not isinstance(item, dict) or "name" not in item or "value" not in item:
            raise LaunchFileError(f"{where}: each include 'arg' needs 'name' and 'value'")
        passed[str(item["name"])] = substitute(str(item["value"]), context, where)
    child = _Context(file=target.resolve(), variables=dict(context.variables))
    try:
        return _parse_file(child, passed, top_level=False)
    except LaunchFileError as exc:
        raise LaunchFileError(f"{exc} (included from {context.file})") from None


def _node(context: _Context, body: dict, arguments: dict[str, str], where: str) -> list[ProcessSpec]:
    _reject_unknown(body, NODE_KEYS, where)
    pkg = substitute(str(_required(body, "pkg", where)), context, where)
    executable = substitute(str(_required(body, "exec", where)), context, where)
    cmd = [find_executable(pkg, executable, where)]
    cmd += shlex.split(substitute(str(body.get("args", "")), context, where))
    ros_args: list[str] = []
    name = body.get("name")
    if name is not None:
        ros_args += ["-r", f"__node:={substitute(str(name), context, where)}"]
    namespace, ns = body.get("namespace"), "/"
    if namespace is not None:
        ns = substitute(str(namespace), context, where)
        ns = ns if ns.startswith("/") else "/" + ns
        ros_args += ["-r", f"__ns:={ns}"]
    for item in body.get("param", []) or []:
        ros_args += _param_args(item, context, where)
    for item in body.get("remap", []) or []:
        if not isinstance(item, dict) or "from" not in item or "to" not in item:
            raise LaunchFileError(f"{where}: each 'remap' needs 'from' and 'to'")
        ros_args += ["-r", f"{substitute(str(item['from']), context, where)}:="
                           f"{substitute(str(item['to']), context, where)}"]
    ros_args += shlex.split(substitute(str(body.get("ros_args", "")), context, where))
    if ros_args:
        cmd += ["--ros-args", *ros_args]
    label = substitute(str(name), context, where) if name is not None else executable
    node = f"{ns.rstrip('/')}/{label}" if name is not None else ""
    return [ProcessSpec(name=label, cmd=cmd, required=_is_required(body, where), source=str(context.file), node=node)]


def _executable(context: _Context, body: dict, arguments: dict[str, str], where: str) -> list[ProcessSpec]:
    _reject_unknown(body, EXECUTABLE_KEYS, where)
    cmd = shlex.split(substitute(str(_required(body, "cmd", where)), context, where))
    if not cmd:
        raise LaunchFileError(f"{where}: 'cmd' is empty")
    name = substitute(str(body.get("name", Path(cmd[0]).name)), context, where)
    return [ProcessSpec(name=name, cmd=cmd, required=_is_required(body, where), source=str(context.file))]


_HANDLERS = {"arg": _arg, "let": _let, "include": _include, "node": _node, "executable": _executable}


def _param_args(item: Any, context: _Context, where: str) -> list[str]:
    if not isinstance(item, dict):
        raise LaunchFileError(f"{where}: each 'param' must be a mapping with name/value or from")
    if "from" in item:
        params_file = Path(substitute(str(item["from"]), context, where))
        if not params_file.is_file():
            raise LaunchFileError(f"{where}: parameter file '{params_file}' not found")
        return ["--params-file", str(params_file)]
    if "name" not in item or "value" not in item:
        raise LaunchFileError(f"{where}: each 'param' needs 'name' and 'value' (or 'from')")
    value = item["value"]
    text = substitute(value, context, where) if isinstance(value, str) else yaml.safe_dump(
        value, default_flow_style=True).strip().removesuffix("...").strip()
    return ["-p", f"{item['name']}:={text}"]


def _is_required(body: dict, where: str) -> bool:
    on_exit = body.get("on_exit")
    if on_exit is None:
        return False
    if str(on_exit) != "shutdown":
        raise LaunchFileError(f"{where}: on_exit '{on_exit}' is not supported (only 'shutdown')")
    return True


def _required(body: dict, key: str, where: str) -> Any:
    if key not in body:
        raise LaunchFileError(f"{where}: missing '{key}'")
    return body[key]


def _reject_unknown(body: dict, allowed: set[str], where: str) -> None:
    unknown = set(body) - allowed
    if unknown:
        raise LaunchFileError(f"{where}: unsupported key(s) {sorted(map(str, unknown))} "
                              f"(supported: {', '.join(sorted(allowed))})")


def substitute(text: str, context: _Context, where: str) -> str:
    """Resolve $(...) substitutions, innermost first."""
    while True:
        match = SUBSTITUTION.search(text)
        if match is None:
            return text
        text = text[: match.start()] + _resolve(match.group(1).split(), context, where) + text[match.end():]


def _resolve(words: list[str], context: _Context, where: str) -> str:
    if not words:
        raise LaunchFileError(f"{where}: empty substitution $()")
    kind, rest = words[0], words[1:]
    if kind == "var" and len(rest) == 1:
        if rest[0] not in context.variables:
            raise LaunchFileError(f"{where}: $(var {rest[0]}) is not a declared argument or let")
        return context.variables[rest[0]]
    if kind == "env" and len(rest) in (1, 2):
        value = os.environ.get(rest[0], rest[1] if len(rest) == 2 else None)
        if value is None:
            raise LaunchFileError(f"{where}: environment variable '{rest[0]}' is not set (and has no default)")
        return value
    if kind == "find-pkg-share" and len(rest) == 1:
        return str(package_share(rest[0], where))
    if kind == "dirname" and not rest:
        return str(context.file.parent)
    raise LaunchFileError(f"{where}: unsupported substitution $({' '.join(words)}) "
                          "(supported: var, env, find-pkg-share, dirname)")


def _prefixes() -> list[Path]:
    return [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]


def _package_prefix(pkg: str, where: str) -> Path:
    for prefix in _prefixes():
        if (prefix / "share" / "ament_index" / "resource_index" / "packages" / pkg).exists():
            return prefix
    raise LaunchFileError(f"{where}: package '{pkg}' not found on AMENT_PREFIX_PATH "
                          "(run `make setup` and `source scripts/env.sh`)")


def package_share(pkg: str, where: str = "launch") -> Path:
    return _package_prefix(pkg, where) / "share" / pkg


def find_executable(pkg: str, executable: str, where: str = "launch") -> str:
    """Where `ros2 run pkg executable` would find it: <prefix>/lib/<pkg>/<executable>."""
    lib = _package_prefix(pkg, where) / "lib" / pkg
    candidate = lib / executable
    if candidate.is_file() and os.access(candidate, os.X_OK):
        return str(candidate)
    available = sorted(p.name for p in lib.glob("*") if p.is_file() and os.access(p, os.X_OK)) if lib.is_dir() else []
    raise LaunchFileError(f"{where}: package '{pkg}' has no executable '{executable}' "
                          f"(available: {', '.join(available) or 'none'})")
