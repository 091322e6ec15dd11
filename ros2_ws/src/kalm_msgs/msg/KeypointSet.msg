# The skill's keypoints detected in one RGBD frame.
std_msgs/Header header          # stamp of the RGBD frame; frame_id = frame of the keypoint positions
string skill                    # skill name the keypoints belong to
string camera_frame             # optical frame of the camera the keypoints were detected in
Keypoint[] keypoints
