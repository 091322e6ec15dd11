from pathlib import Path

import pytest

from kalm_cell.launcher.description import LaunchFileError, parse_launch_file


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_node_args_params_remaps_and_substitutions(tmp_path, test_prefix, monkeypatch):
    monkeypatch.setenv("KALM_TEST_RATE", "15")
    params = _write(tmp_path / "params.yaml", "crasher:\n  ros__parameters:\n    x: 1\n")
    launch = _write(tmp_path / "a.launch.yaml", f"""
launch:
- arg: {{name: label, default: "cell"}}
- let: {{name: full, value: "$(var label)-one"}}
- node:
    pkg: kalm_test_nodes
    exec: crasher
    name: "$(var full)"
    namespace: kalm
    args: "0.1"
    param:
    - {{name: label, value: "$(var label)"}}
    - {{name: rate, value: "$(env KALM_TEST_RATE)"}}
    - {{name: gains, value: [1.0, 2.5]}}
    - {{from: "{params}"}}
    remap:
    - {{from: image, to: /camera/camera/color/image_raw}}
    on_exit: shutdown
""")
    [spec] = parse_launch_file(launch, {"label": "sim"})
    assert spec.name == "sim-one" and spec.required and spec.node == "/kalm/sim-one"
    assert spec.cmd[0] == str(test_prefix / "lib" / "kalm_test_nodes" / "crasher")
    assert spec.cmd[1:] == ["0.1", "--ros-args", "-r", "__node:=sim-one", "-r", "__ns:=/kalm",
                            "-p", "label:=sim", "-p", "rate:=15", "-p", "gains:=[1.0, 2.5]",
                            "--params-file", str(params), "-r", "image:=/camera/camera/color/image_raw"]


def test_include_passes_arguments_and_finds_package_share(tmp_path, test_prefix):
    share = test_prefix / "share" / "kalm_test_nodes"
    _write(share / "child.launch.yaml", """
launch:
- arg: {name: who}
- executable: {cmd: "echo $(var who) $(dirname)", name: echo}
""")
    parent = _write(tmp_path / "parent.launch.yaml", """
launch:
- arg: {name: who, default: parent}
- include:
    file: "$(find-pkg-share kalm_test_nodes)/child.launch.yaml"
    arg: [{name: who, value: "$(var who)-child"}]
""")
    [spec] = parse_launch_file(parent, {})
    assert spec.cmd == ["echo", "parent-child", str(share.resolve())]


@pytest.mark.parametrize(("text", "arguments", "message"), [
    ("launch: [{node: {pkg: kalm_test_nodes, exec: nope}}]", {}, "has no executable 'nope' (available: crasher)"),
    ("launch: [{node: {pkg: no_such_pkg, exec: x}}]", {}, "package 'no_such_pkg' not found"),
    ("launch: [{timer: {period: 1}}]", {}, "unsupported action 'timer'"),
    ("launch: [{node: {exec: crasher}}]", {}, "missing 'pkg'"),
    ("launch: [{arg: {name: skill}}]", {}, "has no default: give skill:=VALUE"),
    ("launch: [{arg: {name: skill, default: a}}]", {"skil": "b"}, "unknown launch argument(s) ['skil']"),
    ("launch: [{executable: {cmd: '$(var nope)'}}]", {}, "$(var nope) is not a declared argument"),
    ("launch: [{executable: {cmd: '$(eval 1+1)'}}]", {}, "unsupported substitution $(eval 1+1)"),
    ("launch:\n- node: {pkg: a\n", {}, "is not valid YAML"),
    ("nodes: []", {}, "top-level 'launch:' list"),
    ("launch: [{node: {pkg: kalm_test_nodes, exec: crasher, on_exit: restart}}]", {}, "on_exit 'restart'"),
    ("launch: [{node: {pkg: kalm_test_nodes, exec: crasher, respawn: 'true'}}]", {},
     "action 1 (node): unsupported key(s) ['respawn']"),
    ("launch: [{node: {pkg: kalm_test_nodes, exec: crasher, launch-prefix: gdb}}]", {}, "['launch-prefix']"),
    ("launch: [{executable: {cmd: 'echo hi', cwd: /tmp}}]", {}, "action 1 (executable): unsupported key(s) ['cwd']"),
])
def test_bad_launch_files_give_one_line_errors(tmp_path, test_prefix, text, arguments, message):
    path = _write(tmp_path / "bad.launch.yaml", text)
    with pytest.raises(LaunchFileError) as err:
        parse_launch_file(path, arguments)
    assert message in str(err.value)
    assert str(path) in str(err.value)
    assert "\n" not in str(err.value)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(LaunchFileError, match="launch file not found"):
        parse_launch_file(tmp_path / "none.launch.yaml")


def test_a_typod_argument_is_named_with_the_closest_declared_one(capsys):
    """Issue 30: `skil_dir:=` was reported as "launch argument 'skill_dir' has no default", naming no typo."""
    from kalm_cell.cli import main
    from kalm_cell.launcher.description import package_share

    launch = package_share("kalm_bringup") / "launch" / "sim_cell.launch.yaml"
    with pytest.raises(LaunchFileError) as err:
        parse_launch_file(launch, {"skil_dir": "skills/x"})
    assert "unknown launch argument(s) ['skil_dir']: did you mean skill_dir:=?" in str(err.value)
    assert "has no default" not in str(err.value)
    assert main(["launch", "kalm_bringup", "sim_cell.launch.yaml", "skil_dir:=x", "sed:=3", "--print"]) == 2
    error = capsys.readouterr().err
    assert "['sed', 'skil_dir']" in error and "for sed:= did you mean seed:=?" in error
    assert "for skil_dir:= did you mean skill_dir:=?" in error
    assert main(["launch", "kalm_bringup", "sim_cell.launch.yaml", "zzz:=1", "--print"]) == 2
    error = capsys.readouterr().err
    assert "unknown launch argument(s) ['zzz'] (declared: camera_distance," in error and "mean" not in error


def test_a_named_node_without_namespace_is_at_the_root_and_an_unnamed_one_has_no_name(tmp_path, test_prefix):
    launch = _write(tmp_path / "b.launch.yaml", """
launch:
- node: {pkg: kalm_test_nodes, exec: crasher, name: alone}
- node: {pkg: kalm_test_nodes, exec: crasher}
""")
    named, unnamed = parse_launch_file(launch, {})
    assert named.node == "/alone" and unnamed.node == ""
