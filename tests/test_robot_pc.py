"""The node executables start wherever ROS is (issue: on apt ROS and in the image no KALM node started).

The robot PC's colcon is the distribution's, run by /usr/bin/python3, not by the project's venv. Here
kalm_bringup is built the way docs/robot.md and the Dockerfile do it (`scripts/robot_pc.sh build`), but by colcon
under the system interpreter; then every executable of that install tree is started in a clean environment that
has only the venv and the workspaces (what `source /opt/ros/jazzy/setup.bash`, `source VENV/bin/activate` and
`source ros2_ws/install/setup.bash` give on the robot PC; scripts/env.sh does both first steps here).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.processes import stop_process

ROOT = Path(__file__).resolve().parents[1]
SYSTEM_PYTHON = Path("/usr/bin/python3")
VENV = Path(sys.prefix)
NODES = {"kalm_franka_bridge", "kalm_executive", "kalm_sim_bridge", "kalm_planner", "kalm_perception",
         "kalm_distill", "kalm_policy"}


def venv_site_packages() -> Path:
    return next((VENV / "lib").glob("python3*/site-packages"))


@pytest.fixture(scope="module")
def system_built(tmp_path_factory) -> Path:
    """kalm_bringup built by `scripts/robot_pc.sh build` with colcon run by /usr/bin/python3; its install tree."""
    if not SYSTEM_PYTHON.exists():
        pytest.fail(f"{SYSTEM_PYTHON} is missing: scripts/setup_system.sh installs python3")
    folder = tmp_path_factory.mktemp("robot_pc")
    workspace = folder / "ws"
    shutil.copytree(ROOT / "ros2_ws" / "src" / "kalm_bringup", workspace / "src" / "kalm_bringup")
    bin_dir = folder / "bin"
    bin_dir.mkdir()
    colcon = bin_dir / "colcon"  # the distribution's colcon: the system interpreter runs it (and setup.py)
    colcon.write_text(f"#!/bin/bash\nPYTHONPATH={venv_site_packages()}${{PYTHONPATH:+:$PYTHONPATH}} "
                      f"exec {SYSTEM_PYTHON} "
                      "-c 'import sys; from colcon_core.command import main; sys.exit(main())' \"$@\"\n")
    colcon.chmod(0o755)
    # ROS and the interfaces on the paths, the venv not active: as after `source /opt/ros/jazzy/setup.bash`.
    command = (f"deactivate && PATH={bin_dir}:$PATH KALM_WS={workspace} "
               f"COLCON_HOME={folder / 'colcon_home'} {ROOT}/scripts/robot_pc.sh build {VENV} "
               "--packages-select kalm_bringup")
    built = clean_run(command, timeout=600)
    assert built.returncode == 0, built.stdout[-3000:] + built.stderr[-3000:]
    assert "every node executable starts" in built.stdout
    return workspace / "install" / "kalm_bringup" / "lib" / "kalm_bringup"


def clean_run(command: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """`command` in bash with nothing of this process's environment but HOME and the workspaces' setup."""
    environment = {"HOME": os.environ["HOME"], "PATH": "/usr/bin:/bin",
                   "KALM_EXTRA_WORKSPACES": os.environ.get("KALM_EXTRA_WORKSPACES", "")}
    return subprocess.run(["bash", "-c", f"source {ROOT}/scripts/env.sh && {command}"], env=environment,
                          capture_output=True, text=True, timeout=timeout)


def test_the_built_executables_do_not_name_the_interpreter_that_built_them(system_built):
    assert {exe.name for exe in system_built.iterdir()} == NODES
    for exe in system_built.iterdir():
        assert exe.read_text().splitlines()[0] == "#!/usr/bin/env python3", exe


@pytest.mark.parametrize("node", sorted(NODES))
def test_each_node_executable_starts_in_a_clean_environment(system_built, node):
    started = clean_run(f"{system_built / node} --help")
    assert started.returncode == 0, started.stderr[-3000:]
    assert started.stdout.startswith(f"usage: {node} "), started.stdout


def test_a_node_from_that_install_tree_comes_up_and_answers_a_parameter_query(system_built, ros_module,
                                                                                 graph_domain):
    from rcl_interfaces.srv import GetParameters

    environment = {"HOME": os.environ["HOME"], "PATH": "/usr/bin:/bin", "ROS_DOMAIN_ID": str(graph_domain)}
    planner = subprocess.Popen(["bash", "-c", f"source {ROOT}/scripts/env.sh && exec {system_built / 'kalm_planner'}"],
                               env=environment, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        answer = ros_module.call(GetParameters, "/kalm_planner/get_parameters",
                                 GetParameters.Request(names=["planning_time_limit"]), appear_timeout=60)
        assert answer.values and answer.values[0].double_value > 0
    finally:
        stop_process(planner)


def dockerfile_steps() -> list[list[str]]:
    """The arguments of every `scripts/robot_pc.sh` call in the Dockerfile's RUN lines, in order."""
    text = (ROOT / "Dockerfile").read_text().replace("\\\n", " ")
    runs = [line[4:] for line in text.splitlines() if line.startswith("RUN ")]
    return [call.split("&&")[0].split() for run in runs for call in run.split("robot_pc.sh")[1:]]


def entrypoint_default(variable: str) -> str:
    line = next(ln for ln in (ROOT / "scripts" / "docker_entrypoint.sh").read_text().splitlines()
                if ln.startswith(f'{variable}="${{{variable}:-'))
    return line.split(":-", 1)[1].rstrip('}"')


def test_the_image_runs_the_robot_pc_steps_where_its_entrypoint_looks():
    home = entrypoint_default("KALM_HOME")
    assert dockerfile_steps() == [["venv", f"{home}/.venv"], ["project", f"{home}/.venv"], ["franka_msgs"],
                                  ["build", f"{home}/.venv"]]
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert f"WORKDIR {home}\n" in dockerfile
    assert f"COPY scripts/docker_entrypoint.sh {home}/entrypoint.sh" in dockerfile
    assert f'ENTRYPOINT ["{home}/entrypoint.sh"]' in dockerfile


@pytest.fixture
def image_layout(system_built, tmp_path) -> dict[str, str]:
    """The image's layout around the install tree item 1 built: KALM_HOME with .venv and ros2_ws, a ROS set-up
    script (this machine's ROS is the venv's wheels: env.sh, then the venv deactivated), a fake `ros2`."""
    home = tmp_path / "kalm"
    home.mkdir()
    (home / ".venv").symlink_to(VENV)
    (home / "ros2_ws").symlink_to(system_built.parents[3])
    ros_setup = tmp_path / "ros_setup.bash"
    ros_setup.write_text(f"source {ROOT}/scripts/env.sh && deactivate\n")
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "ros2").write_text("#!/usr/bin/env python3\nimport sys\nprint(sys.executable, *sys.argv[1:])\n")
    (fake / "ros2").chmod(0o755)
    return {"HOME": os.environ["HOME"], "PATH": f"{fake}:/usr/bin:/bin", "KALM_HOME": str(home),
            "KALM_ROS_SETUP": str(ros_setup)}


def test_the_entrypoint_launches_a_given_launch_file_under_the_venv(image_layout):
    entrypoint = str(ROOT / "scripts" / "docker_entrypoint.sh")
    started = subprocess.run([entrypoint, "robot_cell.launch.yaml", "skill_dir:=/kalm/skills/drawer-open"],
                             env=image_layout, capture_output=True, text=True, timeout=60)
    assert started.returncode == 0, started.stderr
    interpreter, *arguments = started.stdout.split()
    assert Path(interpreter).parent.resolve() == (Path(image_layout["KALM_HOME"]) / ".venv" / "bin").resolve()
    assert arguments == ["launch", "kalm_bringup", "robot_cell.launch.yaml", "skill_dir:=/kalm/skills/drawer-open"]


def test_the_entrypoint_runs_any_other_command_with_the_nodes_startable(image_layout):
    planner = Path(image_layout["KALM_HOME"]) / "ros2_ws" / "install" / "kalm_bringup" / "lib" / "kalm_bringup"
    started = subprocess.run([str(ROOT / "scripts" / "docker_entrypoint.sh"), str(planner / "kalm_planner"),
                              "--help"], env=image_layout, capture_output=True, text=True, timeout=120)
    assert started.returncode == 0, started.stderr[-3000:]
    assert started.stdout.startswith("usage: kalm_planner")
