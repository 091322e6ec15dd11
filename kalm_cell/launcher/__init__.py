"""`kalm launch`: the subset of ROS 2 YAML launch files our node sets use, run as supervised child processes."""
