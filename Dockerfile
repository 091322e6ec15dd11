# Robot-PC image: ROS 2 Jazzy from apt (official ros:jazzy image, Ubuntu 24.04, Python 3.12) + the KALM cell.
# Build: docker build -t kalm-cell .        Run next to franka_bringup / realsense2_camera:
#   docker run --rm -it --network host --ipc host -v $PWD/skills:/kalm/skills -v $PWD/demos:/kalm/demos kalm-cell
FROM ros:jazzy

ARG DEBIAN_FRONTEND=noninteractive
RUN apt-get update && apt-get install -y --no-install-recommends \
        python3-venv python3-pip libusb-1.0-0 libosmesa6 libegl1 libgl1 libgomp1 \
        ros-jazzy-rmw-fastrtps-cpp ros-jazzy-common-interfaces ros-jazzy-visualization-msgs \
        ros-jazzy-control-msgs \
    && (apt-get install -y --no-install-recommends ros-jazzy-franka-msgs || \
        echo "ros-jazzy-franka-msgs not in this apt source: install franka_ros2 on the host") \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /kalm
COPY requirements/lock.txt requirements/lock.txt
COPY scripts/docker_requirements.py scripts/docker_requirements.py
# The same lock as `make setup`, minus what apt's ROS provides (the ros-jazzy-* / colcon wheels are for pip ROS).
# torch's CPU build comes from the PyTorch CPU index (the +cpu local version).
RUN python3 -m venv --system-site-packages /kalm/.venv \
    && python3 scripts/docker_requirements.py requirements/lock.txt > /tmp/requirements.txt \
    && /kalm/.venv/bin/pip install --no-cache-dir --no-deps \
        --extra-index-url https://download.pytorch.org/whl/cpu -r /tmp/requirements.txt

COPY pyproject.toml ./
COPY kalm_runtime kalm_runtime
COPY kalm_msgs_py kalm_msgs_py
COPY kalm_perception kalm_perception
COPY kalm_policy kalm_policy
COPY kalm_planner kalm_planner
COPY kalm_envs kalm_envs
COPY kalm_cell kalm_cell
COPY ros2_ws/src ros2_ws/src
RUN /kalm/.venv/bin/pip install --no-cache-dir --no-deps --no-build-isolation -e . \
    && . /opt/ros/jazzy/setup.sh && cd ros2_ws && colcon build --event-handlers console_cohesion-

COPY scripts/docker_entrypoint.sh /kalm/entrypoint.sh
COPY scripts/fastdds.xml /kalm/fastdds.xml
ENTRYPOINT ["/kalm/entrypoint.sh"]
CMD ["bash"]
