cmake_minimum_required(VERSION 3.8)
project(kalm_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)
find_package(trajectory_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Keypoint.msg"
  "msg/KeypointSet.msg"
  "msg/TrajectoryCandidate.msg"
  "msg/TrajectoryCandidateList.msg"
  "msg/TaskState.msg"
  "srv/DetectKeypoints.srv"
  "srv/SampleTrajectories.srv"
  "srv/CheckFeasibility.srv"
  "srv/ResetCell.srv"
  "srv/PerturbObject.srv"
  "srv/VerifyKeypoints.srv"
  "action/Distill.action"
  "action/RunSkill.action"
  "action/ExecuteTrajectory.action"
  DEPENDENCIES builtin_interfaces std_msgs geometry_msgs sensor_msgs trajectory_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
