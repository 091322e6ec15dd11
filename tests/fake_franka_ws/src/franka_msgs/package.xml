<?xml version="1.0"?>
<package format="3">
  <name>franka_msgs</name>
  <version>1.0.0</version>
  <description>TEST ONLY: wire-compatible subset of franka_ros2's franka_msgs (gripper actions) for bridge tests.</description>
  <maintainer email="maintainers@kalm-cell.org">KALM cell maintainers</maintainer>
  <license>Apache-2.0</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export><build_type>ament_cmake</build_type></export>
</package>
