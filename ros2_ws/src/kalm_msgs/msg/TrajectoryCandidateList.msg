# Candidates in the order they should be tried (best first).
std_msgs/Header header
TrajectoryCandidate[] candidates
