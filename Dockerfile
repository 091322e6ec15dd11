# Robot-PC image: ROS 2 Jazzy from apt (official ros:jazzy image, Ubuntu 24.04, Python 3.12) + the KALM cell.
# Build: docker build -t kalm-cell .        Run next to franka_bringup / realsense2_camera (docs/robot.md):
#   docker run --rm -it --network host --ipc host -v $PWD/skills:/kalm/skills -v $PWD/demos:/kalm/demos kalm-cell
#   docker run ... kalm-cell robot_cell.launch.yaml skill_dir:=/kalm/skills/drawer-open   (a launch file: launched)
FROM ros:jazzy

ARG DEBIAN_FRONTEND=noninteractive
# The ROS packages kalm_bringup's package.xml names (franka_msgs has no Jazzy apt release: robot_pc.sh builds it).
RUN apt-get update && apt-get install -y --no-install-recommends \
        git python3-venv python3-pip libusb-1.0-0 libosmesa6 libegl1 libgl1 libgomp1 \
        ros-jazzy-rmw-fastrtps-cpp ros-jazzy-common-interfaces ros-jazzy-visualization-msgs \
        ros-jazzy-control-msgs ros-jazzy-tf2-msgs \
    && rm -rf /var/lib/apt/lists/*

# The same steps as the native install in docs/robot.md (scripts/robot_pc.sh), in cacheable layers:
# a --system-site-packages venv (apt's rclpy stays visible) with the lock minus apt's ROS, then the project.
WORKDIR /kalm
COPY requirements/lock.txt requirements/lock.txt
COPY scripts/docker_requirements.py scripts/robot_pc.sh scripts/
RUN bash scripts/robot_pc.sh venv /kalm/.venv

COPY pyproject.toml ./
COPY kalm_runtime kalm_runtime
COPY kalm_msgs_py kalm_msgs_py
COPY kalm_perception kalm_perception
COPY kalm_policy kalm_policy
COPY kalm_planner kalm_planner
COPY kalm_envs kalm_envs
COPY kalm_cell kalm_cell
COPY ros2_ws/src ros2_ws/src
RUN bash scripts/robot_pc.sh project /kalm/.venv
# apt's colcon (its /usr/bin/python3) builds the workspace; the executables run the venv's python3, and the
# build fails unless every one of them starts.
RUN . /opt/ros/jazzy/setup.sh && bash scripts/robot_pc.sh franka_msgs && bash scripts/robot_pc.sh build /kalm/.venv

COPY scripts/docker_entrypoint.sh /kalm/entrypoint.sh
COPY scripts/fastdds.xml /kalm/fastdds.xml
ENTRYPOINT ["/kalm/entrypoint.sh"]
CMD ["bash"]
