"""The commands in README.md, docs/robot.md and docs/client.md are checked against what they name (issue: robot.md's
native route could not work; every command must be run by a test here or marked as needing what this machine lacks).

Each ```bash block is a list of commands (continuation lines joined, comments dropped). A command that uses this
repository (`kalm ...`, `ros2 launch|run kalm_bringup ...`, `scripts/...`, `make ...`, `rviz2 -d <our config>`,
`ros2 action send_goal` on a KALM action) is checked here: parsed by the CLI's own parser, launch arguments
against the launch file's declared ones, `-p` parameters against the node's config, files against the tree. Any
other command (the drivers, Docker, apt) must sit in a block marked, on the line above its fence, with
`<!-- needs: WHAT -->`: it is not run on this machine, and the marker says what it takes.
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
DOCS = [ROOT / "README.md", ROOT / "docs" / "robot.md", ROOT / "docs" / "client.md"]
BRINGUP = ROOT / "ros2_ws" / "src" / "kalm_bringup"
NEEDS = re.compile(r"<!--\s*needs:\s*(.+?)\s*-->")
# generic shell that uses nothing of ours and runs anywhere
GENERIC = {"cd", "export", "source", "mkdir", "ls", "cat", "echo", "python3", "sudo", "git"}


@dataclass(frozen=True)
class Command:
    doc: str
    line: int
    words: tuple[str, ...]
    needs: str | None  # the block's `<!-- needs: ... -->` marker

    def __str__(self) -> str:
        return f"{self.doc}:{self.line}: {' '.join(self.words)}"


def placeholders(text: str) -> str:
    """Shell expansions and <angle> placeholders become plain words (the checks read names, not values)."""
    text = re.sub(r"\$\(ros2 pkg prefix kalm_bringup\)/share/kalm_bringup", str(BRINGUP), text)
    text = re.sub(r"\$\([^()]*\)", "VALUE", text)
    text = re.sub(r"\$\{?\w+\}?", "VALUE", text)
    return re.sub(r"<[^<>]+>", "VALUE", text)


def commands(doc: Path) -> list[Command]:
    lines = doc.read_text().splitlines()
    found, index = [], 0
    while index < len(lines):
        if lines[index].strip() != "```bash":
            index += 1
            continue
        needs = NEEDS.search(lines[index - 1]) if index else None
        index += 1
        pending, start = "", index
        while lines[index].strip() != "```":
            text = lines[index].split(" # ")[0].rstrip() if not lines[index].lstrip().startswith("#") else ""
            pending, start = (pending + " " + text.rstrip("\\")) if pending else text.rstrip("\\"), start
            if not text.endswith("\\"):
                for part in re.split(r"\s*(?:&&|;)\s*", pending.strip()):
                    if part:
                        found.append(Command(doc.name, start + 1, tuple(shlex.split(placeholders(part))),
                                             needs.group(1) if needs else None))
                pending, start = "", index + 1
            index += 1
        index += 1
    return found


def all_commands() -> list[Command]:
    return [command for doc in DOCS for command in commands(doc)]


def launch_arguments(launch_file: Path) -> set[str]:
    return {action["arg"]["name"] for action in yaml.safe_load(launch_file.read_text())["launch"] if "arg" in action}


def check_launch(words: list[str], command: Command) -> None:
    assert words[0] == "kalm_bringup", f"{command}: not a kalm_bringup launch file"
    launch_file = BRINGUP / "launch" / words[1]
    assert launch_file.exists(), f"{command}: no launch file {launch_file.relative_to(ROOT)}"
    given = {word.split(":=")[0] for word in words[2:] if ":=" in word}
    unknown = given - launch_arguments(launch_file)
    assert not unknown, f"{command}: {words[1]} declares no argument {sorted(unknown)}"


def node_config(executable: str) -> dict:
    for config in (BRINGUP / "config").glob("*.yaml"):
        for key, section in yaml.safe_load(config.read_text()).items():
            if key.removeprefix("/**/") in (executable, executable.removeprefix("kalm_")):
                return section["ros__parameters"]
    raise AssertionError(f"no config in {BRINGUP / 'config'} for {executable}")


def check_run(words: list[str], command: Command) -> None:
    from kalm_bringup.nodes import NODES

    assert words[0] == "kalm_bringup" and words[1] in NODES, f"{command}: kalm_bringup has no executable {words[1]}"
    parameters = node_config(words[1])
    given = [words[i + 1].split(":=")[0] for i, word in enumerate(words) if word == "-p"]
    unknown = [name for name in given if name not in parameters]
    assert not unknown, f"{command}: {words[1]} has no parameter {unknown}"


def check_kalm(words: list[str], command: Command) -> None:
    from kalm_cell.cli import build_parser

    try:
        build_parser(words[0]).parse_args(words)
    except SystemExit as exc:
        raise AssertionError(f"{command}: `kalm` refuses these arguments (exit {exc.code})") from None
    if words[0] == "launch" and not words[1].startswith("-"):
        check_launch(words[1:], command)


def check_send_goal(words: list[str], command: Command) -> None:
    import importlib

    package, _, name = words[1].split("/")
    action = getattr(importlib.import_module(f"{package}.action"), name)
    fields = set(action.Goal.get_fields_and_field_types())
    given = set(yaml.safe_load(words[2]))
    assert given <= fields, f"{command}: {words[1]} goal has no field {sorted(given - fields)}"


def check_script(words: list[str], command: Command) -> None:
    script = ROOT / words[0]
    assert script.exists(), f"{command}: no {words[0]} in the repository"
    if script.name == "robot_pc.sh":
        steps = re.findall(r"^  (\w+)\)", script.read_text(), re.MULTILINE)
        assert words[1] in steps, f"{command}: robot_pc.sh has no step {words[1]} ({steps})"


def check(command: Command) -> bool:
    """Check a command of ours and return True; False when it is not one (then it needs a marker)."""
    words = list(command.words)
    while words and "=" in words[0] and not words[0].startswith("-"):  # VAR=value prefixes
        words = words[1:]
    if words and words[0] == "bash" and len(words) > 1:
        words = words[1:]
    if not words:
        return True
    head = words[0]
    if head == "kalm":
        check_kalm(words[1:], command)
    elif head == "make":
        targets = re.findall(r"^([\w-]+):", (ROOT / "Makefile").read_text(), re.MULTILINE)
        assert set(words[1:]) <= set(targets), f"{command}: the Makefile has no target {words[1:]}"
    elif head.startswith("scripts/"):
        check_script(words, command)
    elif head == "ros2" and words[1:2] == ["launch"] and words[2:3] == ["kalm_bringup"]:
        check_launch(words[2:], command)
    elif head == "ros2" and words[1:2] == ["run"] and words[2:3] == ["kalm_bringup"]:
        check_run(words[2:], command)
    elif head == "ros2" and words[1:3] == ["action", "send_goal"] and words[3].startswith("/kalm/"):
        check_send_goal(words[3:], command)
    elif head == "rviz2" and str(BRINGUP) in " ".join(words):
        path = Path(words[words.index("-d") + 1])
        assert path.exists(), f"{command}: no {path}"
    elif head in GENERIC and not (head == "source" and words[1].startswith("/opt/ros")):
        if head == "source" and not words[1].startswith(("/", "VALUE", "~")):
            assert (ROOT / words[1]).exists(), f"{command}: no {words[1]} in the repository"
    else:
        return False
    return True


def test_the_docs_have_commands_to_check():
    found = all_commands()
    assert {c.doc for c in found} == {"README.md", "robot.md", "client.md"}
    assert sum(c.words[0] == "kalm" for c in found) >= 3


@pytest.mark.parametrize("command", all_commands(), ids=str)
def test_each_documented_command_is_checked_or_marked_as_needing_what_this_machine_lacks(command):
    if not check(command):
        assert command.needs, f"{command}: not checkable here and its block has no <!-- needs: ... --> marker"


def test_the_checks_catch_a_wrong_command():
    wrong = [("kalm run --no-such-option", "refuses"), ("ros2 launch kalm_bringup sim_cell.launch.yaml skil_dir:=x",
                                                         "declares no argument"),
             ("ros2 run kalm_bringup kalm_franka_bridge --ros-args -p armd:=true", "no parameter"),
             ("scripts/robot_pc.sh install VENV", "no step")]
    for text, complaint in wrong:
        with pytest.raises(AssertionError, match=complaint):
            check(Command("test", 1, tuple(shlex.split(text)), None))
    assert not check(Command("test", 1, ("docker", "build", "."), None))


# where the docs find what `make demo` (`kalm demo`) wrote: `$(ls -d runs/*-demo/... | tail -n 1)`
DEMO_GLOB = re.compile(r"\$\(ls -d (runs/\S+) \| tail -n 1\)")


def test_the_docs_find_what_make_demo_writes_where_it_writes_it(tmp_path, monkeypatch):
    """Issue 30: the README named a `skills/` folder that `make demo` never writes (its skill is under
    runs/<timestamp>-demo/skills/). Each `ls -d runs/...` glob of the docs must match a folder `kalm demo` makes
    (its steps stubbed: record, distill, export, train and the trials, which write the folders, are not run)."""
    import fnmatch

    from kalm_cell import demo_cli, skill_demos

    globs = sorted({g for doc in DOCS for g in DEMO_GLOB.findall(doc.read_text())})
    assert "runs/*-demo/skills/drawer-open" in globs, globs
    made: list[Path] = []
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(demo_cli, "_kalm", lambda *args: made.extend(Path(a) for a in args if "/" in a))
    monkeypatch.setattr(demo_cli, "_distill", lambda bags, text, skill_dir, log: made.append(skill_dir))
    monkeypatch.setattr(skill_demos, "demo_bags", lambda demos: [])
    monkeypatch.setattr(skill_demos, "export_policy_demos", lambda bags, skill_dir: [])

    def trials(skill_dir, task, *args, **kwargs):
        made.append(skill_dir)
        report = skill_dir.parents[1] / "report.md"
        report.parent.mkdir(parents=True, exist_ok=True)
        report.write_text("")
        return report

    monkeypatch.setattr(demo_cli, "run_trials", trials)
    assert demo_cli.run(build_demo_args()) == 0
    relative = {str(path.relative_to(tmp_path)) for path in made if path.is_absolute()}
    for pattern in globs:
        assert any(fnmatch.fnmatch(path, pattern) for path in relative), f"{pattern} matches none of {relative}"


def build_demo_args():
    from kalm_cell.cli import build_parser

    return build_parser("demo").parse_args(["demo"])
