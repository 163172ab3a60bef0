# State of the whole-body controller, published at >= 10 Hz.
std_msgs/Header header
# idle | tracking | holding | latched
string mode
# Why the controller is in this mode (empty when tracking normally).
string reason
# Wrench safety guard.
bool guard_latched
# Which wrist tripped the guard: left | right | "" when not latched.
string guard_side
# The wrench that tripped the guard (force N, torque N*m), zero when not latched.
geometry_msgs/Wrench guard_wrench
# Tracking errors of the end-effector targets: position (m) and orientation (rad).
float64 left_position_error
float64 right_position_error
float64 left_orientation_error
float64 right_orientation_error
# Time spent in the QP solve of the last cycle (s).
float64 qp_solve_time
# Age of the chunk being executed, now - header.stamp (s); -1 when there is none.
float64 chunk_age
