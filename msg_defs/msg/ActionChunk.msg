# One action chunk predicted by the MoF policy.
# header.stamp: time of the newest observation the policy used.
# header.frame_id / frame_id: the base frame the targets are expressed in, at header.stamp.
std_msgs/Header header
# Seconds between consecutive actions (0.2 s at 5 Hz); action i is due at header.stamp + i*dt.
float64 dt
uint32 horizon
uint32 action_dim
# One name per action channel, e.g. left_pos_x ... right_gripper, head_look_x.
string[] channel_names
# horizon x action_dim, row-major, canonical layout: per arm position, rotation column 1,
# rotation column 2, gripper; then the head look-at point (real-robot layout).
float32[] actions
string frame_id
