# The arm controller the Franka bridge commands, for franka_ros2's franka.launch.py (which loads none):
#   ros2 run controller_manager spawner fr3_arm_controller \
#     --controller-type joint_trajectory_controller/JointTrajectoryController \
#     --param-file $(ros2 pkg prefix kalm_bringup)/share/kalm_bringup/config/franka_ros2/fr3_arm_controller.yaml
# Its parameters are franka_fr3_moveit_config's fr3_ros_controllers.yaml (franka_ros2 v3.4.0), the controller
# moveit.launch.py spawns, plus the end-at-rest rule the bridge's segments keep (docs/robot.md, section 2).
/**/fr3_arm_controller:
  ros__parameters:
    command_interfaces:
      - effort
    state_interfaces:
      - position
      - velocity
    joints:
      - fr3_joint1
      - fr3_joint2
      - fr3_joint3
      - fr3_joint4
      - fr3_joint5
      - fr3_joint6
      - fr3_joint7
    allow_nonzero_velocity_at_trajectory_end: false
    gains:
      fr3_joint1: { p: 600., d: 30., i: 0., i_clamp: 1. }
      fr3_joint2: { p: 600., d: 30., i: 0., i_clamp: 1. }
      fr3_joint3: { p: 600., d: 30., i: 0., i_clamp: 1. }
      fr3_joint4: { p: 600., d: 30., i: 0., i_clamp: 1. }
      fr3_joint5: { p: 250., d: 10., i: 0., i_clamp: 1. }
      fr3_joint6: { p: 150., d: 10., i: 0., i_clamp: 1. }
      fr3_joint7: { p: 50., d: 5., i: 0., i_clamp: 1. }
