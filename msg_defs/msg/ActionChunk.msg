# One action chunk predicted by the MoF policy.
# header.stamp: time of the newest observation the policy used.
# header.frame_id: the base frame the targets are expressed in, at header.stamp ("base"); the one
# frame field of the message, as in every stamped ROS message.
std_msgs/Header header
# Seconds between consecutive actions (0.2 s at 5 Hz); action i is due at header.stamp + i*dt.
float64 dt
uint32 horizon
uint32 action_dim
# One name per action channel (mof_core.action_space.ActionLayout), e.g. the 20-D bimanual layout:
# left.pos.x left.pos.y left.pos.z left.col1.x ... left.col2.z right.pos.x ... right.col2.z
# left.gripper right.gripper; the real-robot layout adds look_at.x look_at.y look_at.z.
string[] channel_names
# horizon x action_dim, row-major, in the order of channel_names: per arm the position, rotation
# column 1 and rotation column 2 (left arm, then right), then the grippers, then (real-robot
# layout) the head look-at point.
float32[] actions
