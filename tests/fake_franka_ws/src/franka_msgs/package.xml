<?xml version="1.0"?>
<package format="3">
  <name>franka_msgs</name>
  <version>3.4.0</version>
  <description>TEST ONLY: whole-file copies of five franka_msgs interfaces of franka_ros2 v3.4.0 (gripper actions, ErrorRecovery) for bridge tests.</description>
  <maintainer email="maintainers@kalm-cell.org">KALM cell maintainers</maintainer>
  <license>Apache-2.0</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export><build_type>ament_cmake</build_type></export>
</package>
