# One distilled task keypoint, as detected in one RGBD view.
uint32 id                       # index of the keypoint in the skill (stable across views)
geometry_msgs/Point position    # 3-D position in header.frame_id of the enclosing KeypointSet (metres)
float32[] feature               # appearance/geometry descriptor used for conditioning (may be empty)
float32 score                   # match confidence in [0, 1]; 0 when not found
int32 pixel_u                   # image column of the match, -1 if unknown
int32 pixel_v                   # image row of the match, -1 if unknown
bool found                      # false when the correspondence returned no match
