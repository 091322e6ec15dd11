<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <!-- A copy of ros2/geometry2 tf2_msgs (jazzy, 0.36.4) messages only, for pip ROS, which lacks it; built only
       where the distribution has no tf2_msgs (ros2_ws/src/compat/README.md). -->
  <name>tf2_msgs</name>
  <version>0.36.4</version>
  <description>tf2_msgs messages (TFMessage, TF2Error), identical to ros2/geometry2 jazzy.</description>
  <maintainer email="maintainers@kalm-cell.org">KALM cell maintainers</maintainer>
  <license>BSD</license>
  <url type="website">https://github.com/ros2/geometry2</url>
  <author>Eitan Marder-Eppstein</author>
  <author email="tfoote@osrfoundation.org">Tully Foote</author>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>builtin_interfaces</depend>
  <depend>geometry_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
