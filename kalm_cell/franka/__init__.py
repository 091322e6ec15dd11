"""The real cell: a Franka (franka_ros2) behind the same ExecuteTrajectory interface as the MuJoCo cell."""
